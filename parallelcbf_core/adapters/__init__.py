"""Adapters from the batched, filtered vector envs to RL libraries (in the spirit of Isaac
Lab's ``isaaclab_rl`` wrappers): each steps the whole batch at once and hands the filter's
``info["safety"]`` to the library's logging.

* ``adapters.sb3``: ``SB3VecEnv``, a Stable-Baselines3 ``VecEnv``, and ``SafetyLogCallback``.
* ``adapters.skrl``: ``SkrlVecEnv``, an skrl env wrapper (torch in and out).

Each module imports its library, so import the one you use (``pip install
stable-baselines3`` / ``skrl``; both are in the ``rl`` extra).
"""
