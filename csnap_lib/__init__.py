"""csnap_lib: the tested helper library of the CenterSnap course.

Modules follow the data flow of the course (each notebook introduces one or two of them):
``config`` and ``paths`` -> ``geometry`` -> ``shapes`` -> ``scenes`` -> ``render`` -> ``depth_noise`` ->
``dataset`` -> ``targets`` -> ``models`` -> ``losses`` / ``train`` -> ``inference`` -> ``refine`` ->
``metrics`` -> ``viz``. Importing the package imports nothing heavy; import the module you need.
"""

__version__ = "0.1.0"
