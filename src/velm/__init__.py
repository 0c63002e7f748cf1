"""velm: verified safe exploration in reinforcement learning over learned symbolic models."""

__version__ = "0.1.0"

from velm.benchmarks import make  # noqa: E402  (also registers the Gymnasium ids velm/<Name>-v0)

__all__ = ["make", "__version__"]
