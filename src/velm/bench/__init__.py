"""Speed and precision measurements behind ``velm bench`` and the scripts in bench/.

The top layer beside the CLI: its modules may import any velm package, and only ``velm.cli`` (and the
bench/ scripts and tests) import them. Nothing is loaded here; import the submodule you need:

- ``velm.bench.cases``: the per-benchmark reach cases (model, controller, initial box) and simulation
  fixtures used by the reach tests and ``velm bench reach``;
- ``velm.bench.reach``: ``velm bench reach`` (reach set precision and seconds per benchmark);
- ``velm.bench.shield``: ``velm bench shield`` (distil, verify and shield real episodes);
- ``velm.bench.model``: ``velm bench model`` (model-learning error and seconds per backend).
"""
