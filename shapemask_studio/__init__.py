"""ShapeMask Studio: a 3D human body from a frontal and a lateral binary mask."""

__version__ = "0.1.0"
