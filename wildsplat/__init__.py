"""wildsplat: uncalibrated photos or a video to a Gaussian-Splatting-ready reconstruction."""

from wildsplat.errors import WildsplatError
from wildsplat.reconstruction import Camera, DenseCloud, Image, Point3D, Reconstruction

__version__ = "0.1.0"

__all__ = ["Camera", "DenseCloud", "Image", "Point3D", "Reconstruction", "WildsplatError", "__version__"]
