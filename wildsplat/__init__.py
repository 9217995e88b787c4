"""wildsplat: uncalibrated photos or a video to a Gaussian-Splatting-ready reconstruction."""

# pycolmap's extension exports the symbols of its own statically linked zlib; when it loads
# before OpenCV and Pillow, their PNG writers bind to it and crash with a double free. Loading
# both first keeps every library on its own zlib, whatever the caller imports later.
import cv2  # noqa: F401
from PIL import Image as _PILImage  # noqa: F401

from wildsplat.errors import WildsplatError
from wildsplat.reconstruction import Camera, DenseCloud, Image, Point3D, Reconstruction

__version__ = "0.1.0"

__all__ = ["Camera", "DenseCloud", "Image", "Point3D", "Reconstruction", "WildsplatError", "__version__"]
