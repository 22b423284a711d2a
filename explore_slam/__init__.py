"""explore_slam: local map-based exploration for mobile robots (Ryu & Chung), with SLAM."""

from __future__ import annotations

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
