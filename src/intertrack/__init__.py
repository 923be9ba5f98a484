"""intertrack: template-free tracking of a human and the object they handle, in 3D, from one RGB video.

Layers (each imports only the ones above it in this list):
``structures`` -> ``ops`` -> ``body`` -> ``eval`` / ``data`` -> ``cli``.
"""

__version__ = "0.1.0"
