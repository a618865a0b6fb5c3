"""Figures of the course: image overlays, 3D views, maps, latent spaces, metric curves (one module each)."""
