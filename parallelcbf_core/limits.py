"""Bounds on sizes that a campaign spec and a saved file share (one definition for both)."""

from __future__ import annotations

import itertools

#: upper bounds of counts and sizes: far above any campaign this project runs
MAX_SEED = 2**62  # seeds and offsets: their sums stay inside torch's 64-bit seeds
MAX_ATTEMPTS = 10**8
MAX_SHARD_ATTEMPTS = 10**6
MAX_ENVS = 2**20
MAX_STEPS = 10**6
MAX_EPOCHS = 10**5
MAX_ITERATIONS = 10**6
MAX_BATCH = 2**24
MAX_EPISODES = 10**7
MAX_WIDTH = 2**16
MAX_LAYERS = 64
#: the state size per channel of a state-space policy (the Mamba paper uses 16)
MAX_STATE = 2**10


#: The most weights a policy network may have (about 400 MB in float32 for the actor and the
#: critic each): a config asking for more is refused before anything is allocated, whether it
#: comes from a campaign spec (``policies.NetworkSettings``) or from a saved file
#: (``algorithms.policies.PolicyConfig``).
MAX_PARAMETERS = 10**8


def parameter_estimate(backbone: str, hidden_sizes: tuple[int, ...] | list[int],
                       hidden_size: int, num_layers: int, d_model: int,
                       io_width: int = 0, num_heads: int = 1, context: int = 1,
                       d_state: int = 16) -> int:
    """The weight count of one network's hidden layers, ``io_width`` (the input plus output
    sizes) added to the first and last: what a config asks memory for.

    For the Transformer it bounds the real count of the actor and of the critic each: per
    layer ``12 d^2 + 13 d`` (attention, feed-forward, norms) plus a ``num_heads x context``
    age bias, and the input, final norm and heads."""
    if backbone == "mlp":
        widths = [int(h) for h in hidden_sizes]
        inner = sum(a * b for a, b in itertools.pairwise(widths)) + sum(widths)
        return inner + io_width * (widths[0] + widths[-1] if widths else 1)
    if backbone == "gru":
        return 6 * hidden_size * (hidden_size + io_width) * num_layers
    if backbone == "ssm":  # exact, the input and final LayerNorm and heads aside
        from parallelcbf_core.algorithms.ssm import layer_parameters

        return layer_parameters(d_model, d_state) * num_layers + io_width * d_model
    per_layer = 12 * d_model * d_model + 13 * d_model + num_heads * context
    return per_layer * num_layers + io_width * (d_model + 2) + 3 * d_model + 1
