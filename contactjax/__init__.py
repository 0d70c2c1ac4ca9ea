"""contactjax: contact-state segmentation and contact geometry from tool poses."""

from . import _config  # noqa: F401  (enables float64 before any array is made)

__version__ = "0.1.0"
