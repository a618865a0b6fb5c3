"""Neural networks of the course: the shape auto-encoder and the CenterSnap network."""
