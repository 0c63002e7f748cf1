"""MBPPO-Lagrangian (Jayant and Bhatnagar, NeurIPS 2022), the paper's model-based Lagrangian baseline: an
ensemble of neural dynamics models learned from the real transitions (:mod:`velm.mbppo.ensemble`) and
PPO-Lagrangian trained on truncated rollouts of it (:mod:`velm.mbppo.rollout`, :mod:`velm.mbppo.ppo`,
:mod:`velm.mbppo.lagrange`); the settings are :class:`velm.mbppo.config.MBPPOConfig`. The training method that
drives them over real episodes is :mod:`velm.train.methods.mbppo_lag`.

Importing this package loads nothing heavy: torch is imported by the modules that need it.
"""
