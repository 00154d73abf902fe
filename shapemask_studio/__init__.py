"""ShapeMask Studio: a 3D human body from a frontal and a lateral binary mask."""

import os as _os

__version__ = "0.1.0"

#: The most pixels a mask image may have (``core.masks.read_mask_image`` refuses larger ones: a decompression bomb).
MAX_IMAGE_PIXELS = 80_000_000

#: OpenCV's own cap on the pixels it decodes, the same (read once, when cv2 loads: so here, before any module of
#: ours imports it): an image whose size Pillow cannot read from its header (a Radiance .hdr) is then refused by
#: the decoder, not decoded at gigabytes first. A process that set it already, or loaded cv2 before importing
#: us, keeps its own.
_os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_IMAGE_PIXELS))
