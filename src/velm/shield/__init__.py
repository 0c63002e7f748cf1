"""The runtime shield (paper Algorithm 2) and its statistics."""

from velm.shield.pointeval import PointEnclosure
from velm.shield.shield import Shield, ShieldStats

__all__ = ["PointEnclosure", "Shield", "ShieldStats"]
