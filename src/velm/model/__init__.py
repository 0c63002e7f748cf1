"""Symbolic environment models F(s, a) = f(s, a) + [-eps, eps]."""

from velm.model.symbolic import SymbolicModel

__all__ = ["SymbolicModel"]
