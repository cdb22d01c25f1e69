"""SB3 policies for the fleet: the paper's late-fusion network and a CPU-sized variant."""

from __future__ import annotations

from typing import Any

from floodrl.policy.extractors import (
    FAST_SPEC,
    PAPER_SPEC,
    SPECS,
    FleetPolicy,
    LateFusionExtractor,
    LateFusionSpec,
    PrivilegedValueHead,
    critic_state_dim,
)

__all__ = ["FAST_SPEC", "PAPER_SPEC", "SPECS", "FleetPolicy", "LateFusionExtractor",
           "LateFusionSpec", "PrivilegedValueHead", "critic_state_dim", "policy_kwargs"]


def policy_kwargs(arch: str, critic_blocks: int = 0, hint_logit: float = 0.0) -> dict[str, Any]:
    """``policy_kwargs`` for :class:`FleetPolicy` (or SB3's ``MultiInputPolicy``) with a
    late-fusion extractor.

    The extractor is shared by the policy and value heads, and the heads are single linear
    layers on its features (``net_arch=dict(pi=[], vf=[])``): the fusion MLP is the paper's
    last hidden layer. ``normalize_images=False``: the extractor scales the image itself, after
    downsampling it.

    Args:
        arch: ``"paper"`` or ``"fast"``.
        critic_blocks: 0, or ``B`` for :class:`FleetPolicy`'s privileged critic (a key only
            then, so other models' kwargs are as before).
        hint_logit: 0, or ``β`` for :class:`FleetPolicy`'s residual policy over the planner's
            advice (a key only then).

    Raises:
        ValueError: On an unknown architecture.
    """
    if arch not in SPECS:
        raise ValueError(f"policy.arch: unknown architecture {arch!r}; expected one of "
                         f"{', '.join(SPECS)}")
    kwargs: dict[str, Any] = {
        "features_extractor_class": LateFusionExtractor,
        # The spec itself, not its name, so a saved model rebuilds its own network even after
        # the named presets change.
        "features_extractor_kwargs": {"arch": SPECS[arch]},
        "net_arch": {"pi": [], "vf": []},
        "share_features_extractor": True,
        "normalize_images": False,
    }
    if critic_blocks:
        kwargs["critic_blocks"] = int(critic_blocks)
    if hint_logit:
        kwargs["hint_logit"] = float(hint_logit)
    return kwargs
