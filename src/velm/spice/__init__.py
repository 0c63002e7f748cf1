"""SPICE (Anderson, Chaudhuri, Dillig, ICLR 2023) as a baseline in velm's harness: a piecewise-linear MARS model
of degree 1 with an error bound (:mod:`velm.spice.mars`), safe and unsafe polytopes derived from the card's
safety formula (:mod:`velm.spice.polytope`), and the per-step weakest-precondition shield over a short horizon
with its fallback (:mod:`velm.spice.shield`). The training loop is :mod:`velm.train.methods.spice`.

Importing this package loads nothing heavy: each module is imported where it is used.
"""
