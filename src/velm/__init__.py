"""velm: verified safe exploration in reinforcement learning over learned symbolic models."""

__version__ = "0.1.0"

from velm.benchmarks import make  # noqa: E402  (also registers the Gymnasium ids velm/<Name>-v0)
from velm import train  # noqa: E402,F401  (callable: velm.train("pendulum") runs Algorithm 1)

__all__ = ["make", "train", "__version__"]
