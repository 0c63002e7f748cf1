"""Safety formulas: parse, evaluate, concrete loss (Definition 3) and sound box loss (Definition 4).

>>> spec = parse("abs(theta) <= 0.4", ["theta", "omega"])
>>> bool(spec.holds([0.3, 5.0]))
True
"""

from velm.spec.atom import Atom
from velm.spec.spec import STRICT_ZERO_LOSS, Spec, parse

__all__ = ["Atom", "Spec", "parse", "STRICT_ZERO_LOSS"]
