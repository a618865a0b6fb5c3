"""csnap_lib: the tested helper library of the CenterSnap course.

Modules follow the data flow of the course (each notebook introduces one or two of them):
``config``, ``paths``, ``utils``, ``cli`` -> ``geometry`` -> ``shapes`` -> ``scenes`` -> ``render`` ->
``depth_noise`` -> ``dataset`` -> ``layout`` and ``facing`` -> ``targets`` -> ``losses`` -> ``models`` ->
``weights`` -> ``quantize`` -> ``train`` -> ``inference`` -> ``refine`` -> ``metrics`` -> ``viz`` ->
``evaluate`` -> ``bench`` and ``camera_sweep``. A module imports only modules before it in this chain (the
command lines, ``train.cli`` and ``__main__``, sit on top).
``docs/library.md`` says what lives where. Importing the package imports nothing heavy; import the module
you need.
"""

__version__ = "0.1.0"
