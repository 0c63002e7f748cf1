"""The ten benchmarks of the paper as Gymnasium environments, and benchmark cards."""

from velm.benchmarks.adapters import SafetyGymnasiumAdapter
from velm.benchmarks.card import Card, NoiseSpec, card_from_dict, load_card
from velm.benchmarks.env import VelmEnv
from velm.benchmarks.registry import card, gym_id, make, names, register_all, resolve_card
from velm.benchmarks.rollout import Transitions, collect

register_all()

__all__ = [
    "Card", "NoiseSpec", "VelmEnv", "SafetyGymnasiumAdapter", "Transitions",
    "card", "card_from_dict", "collect", "gym_id", "load_card", "make", "names", "register_all", "resolve_card",
]
