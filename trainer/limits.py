"""What an estimator may serve: the range of a mask threshold and the largest margin.

numpy-free and torch-free, so that the API schemas (and with them the client SDK)
take the bounds from here instead of writing them again.
"""

from __future__ import annotations

THRESHOLD_RANGE = (-1.0, 1.0)
"""A mask threshold's bounds: the range of the bounded safety values."""
MAX_MARGIN = 1.0
"""The largest margin a checkpoint serves (scaled state units)."""
