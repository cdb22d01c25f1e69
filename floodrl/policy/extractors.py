"""Late-fusion features extractors for the fleet's ``Dict`` observation (paper section 3.5).

The observation holds, for a fleet of ``N`` drones,

* ``image`` — uint8 ``(C·N, H, W)`` egocentric crops, drone-major: channels ``C·i … C·i+3`` are
  drone ``i``'s terrain, infrastructure, flood/damage and coverage views (``H = W =
  observation.crop_px``, 96 by default); with ``observation.context_window_m``, ``C = 7``:
  channel ``C·i+4`` is the damage prior over the layer window, which the first CNN reads with the
  other four, and ``C·i+5``, ``C·i+6`` are the wide context view (damage prior, coverage), which a
  second small CNN (:data:`CONTEXT_CHANNELS` in, ``LateFusionSpec.context_embed`` out, also
  shared across drones) encodes beside the first. :class:`FleetPolicy` hands it to the extractor as
  uint8, which downsamples it (antialiased, in uint8) and only then scales it to [0, 1]:
  converting and dividing the full-size image first cost a third of a CPU training step. In
  training, :class:`floodrl.experiment.fleet_ppo.FleetPPO` resamples each decision's image once
  (:meth:`LateFusionExtractor.resample_observation`) and stores that, so the extractor receives
  images already at its input size, which it passes on unchanged (the same values).
* ``vector`` — float32 ``(4·N,)``, drone-major: drone ``i``'s ``x``, ``y`` (normalised by the map
  size), ``sin θ`` and ``cos θ``.

Both extractors share one pattern ("late fusion"): a CNN encodes each drone's 4-channel crop and
a small MLP each drone's 4 kinematic values, with the **weights shared across drones** (the
drones are processed as one batch of ``B·N``); the per-drone embeddings are concatenated in drone
order and a fusion MLP maps the fleet's concatenation to the features the policy and value heads
read. The heads for ``MultiDiscrete([3] * N)`` are SB3's (one linear layer from the features,
``net_arch=dict(pi=[], vf=[])``, see :func:`floodrl.policy.policy_kwargs`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.policies import BasePolicy, MultiInputActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from floodrl.sim.env import critic_state_dim

CHANNELS_PER_DRONE = 4
CONTEXT_CHANNELS = 2
CONTEXT_LOCAL_CHANNELS = 1  # the damage prior beside the layers, with context channels
VECTOR_PER_DRONE = 4
HINT_KEY = "hint"  # the planner's advice, (3N,) uint8 one-hots (floodrl.experiment.planner_hint)


@dataclass(frozen=True)
class LateFusionSpec:
    """Sizes of one late-fusion network.

    Attributes:
        input_px: The crops are resampled (antialiased bilinear) to ``input_px × input_px``
            pixels before the CNN; equal to the observation's crop size means no resampling.
        stem_channels: Output channels of the strided 5×5 stem convolution (stride 2).
        block_channels: Output channels of each 3×3 convolution block, each followed by ReLU.
        pool: Blocks halve the map by 2×2 max-pooling after a stride-1 convolution (the
            paper's), or, when False, by a stride-2 convolution (a quarter of the work).
        cnn_embed: Per-drone visual embedding size (a linear layer after flattening).
        kin_hidden: Hidden and output sizes of the per-drone kinematic MLP.
        fusion_hidden: Hidden and output sizes of the fleet fusion MLP; the last one is the
            features dimension the heads read.
        context_embed: Per-drone embedding of the context channels, when the observation
            has them: a 16-channel 5×5 stride-2 stem, two 3×3 stride-2 convolutions of 32
            channels, average-pooled to 4×4 (512 values), a linear layer to this size.
    """

    input_px: int
    stem_channels: int
    block_channels: tuple[int, ...]
    cnn_embed: int
    kin_hidden: tuple[int, ...]
    fusion_hidden: tuple[int, ...]
    pool: bool = True
    context_embed: int = 64


PAPER_SPEC = LateFusionSpec(
    input_px=96,
    stem_channels=32,
    block_channels=(64, 128, 256),
    cnn_embed=512,
    kin_hidden=(32, 64),
    fusion_hidden=(1024, 512),
)
"""The paper's network (section 3.5).

Stated by the paper: a 5×5 stride-2 stem, three 3×3 blocks with 2×2 max-pooling and ReLU, 96×96
input → 256 × 6 × 6 → a 512 embedding per drone; a 32 → 64 kinematic MLP; 576 per drone, 1,728
for three drones; a 1,024 → 512 fusion MLP. **Chosen here** where the paper is silent: the stem
has 32 channels and padding 2 (96 → 48 px), the blocks have 64, 128, 256 channels with padding 1
(48 → 24 → 12 → 6 px after pooling), the 256 × 6 × 6 = 9,216 map is flattened into a linear
layer to 512, and every layer is followed by ReLU.
"""

FAST_SPEC = LateFusionSpec(
    input_px=32,
    stem_channels=16,
    block_channels=(32, 32),
    cnn_embed=128,
    kin_hidden=(32, 32),
    fusion_hidden=(256,),
    pool=False,
)
"""A CPU-sized variant of the same late fusion: crops resampled to 32×32 px inside the network
(antialiased; 6 m per pixel for the camera channels), a 16-channel 5×5 stride-2 stem (32 → 16 px),
two 3×3 stride-2 blocks of 32 channels (16 → 8 → 4 px, 512 values), a 128 embedding per drone, a
32 → 32 kinematic MLP and one fusion layer of 256. About 160× fewer multiply-adds per drone than
:data:`PAPER_SPEC` (0.9 M against 139 M)."""

SPECS: dict[str, LateFusionSpec] = {"paper": PAPER_SPEC, "fast": FAST_SPEC}


def _mlp(sizes: tuple[int, ...], in_dim: int) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for size in sizes:
        layers += [nn.Linear(in_dim, size), nn.ReLU()]
        in_dim = size
    return nn.Sequential(*layers), in_dim


class LateFusionExtractor(BaseFeaturesExtractor):
    """Per-drone CNN + kinematic MLP with shared weights, fused across the fleet.

    Args:
        observation_space: ``Dict`` with ``image`` ``(C·N, H, W)`` uint8 (``C`` = 4, or 7
            with context channels) and ``vector`` ``(4·N,)`` float32.
        arch: ``"paper"`` or ``"fast"`` (a key of :data:`SPECS`), or a :class:`LateFusionSpec`.
        image_scale: Factor applied to the image after downsampling: ``1/255`` for raw uint8
            values (SB3 with ``normalize_images=False``, as :func:`floodrl.policy.policy_kwargs`
            sets), ``1.0`` if the caller already scaled it to [0, 1].

    Attributes:
        n_drones: ``N``, from the image's channel count.
        channels_per_drone: ``C``, 4 or 7.
        local_channels: Channels the first CNN reads per drone, 4 or 5.
        per_drone_dim: Size of one drone's concatenated embedding (576 for the paper's network
            without context channels).
        fleet_dim: ``N · per_drone_dim`` (1,728 for the paper's network and three drones).

    Raises:
        ValueError: If the space is not such a ``Dict`` or ``arch`` is unknown.
    """

    def __init__(self, observation_space: gym.spaces.Dict, arch: str | LateFusionSpec = "fast",
                 image_scale: float = 1.0 / 255.0):
        spec = _resolve_spec(arch)
        image_space, vector_space = _check_space(observation_space)
        channels, height, width = (int(s) for s in image_space.shape)
        super().__init__(observation_space, features_dim=spec.fusion_hidden[-1])
        self.spec = spec
        self.n_drones = int(vector_space.shape[0]) // VECTOR_PER_DRONE
        self.channels_per_drone = channels // self.n_drones
        self.crop_px = (height, width)
        self.image_scale = float(image_scale)
        with_context = self.channels_per_drone > CHANNELS_PER_DRONE
        self.local_channels = CHANNELS_PER_DRONE + (CONTEXT_LOCAL_CHANNELS if with_context else 0)

        convs: list[nn.Module] = [
            nn.Conv2d(self.local_channels, spec.stem_channels, kernel_size=5, stride=2, padding=2),
            nn.ReLU(),
        ]
        in_ch = spec.stem_channels
        for out_ch in spec.block_channels:
            if spec.pool:
                convs += [nn.Conv2d(in_ch, out_ch, kernel_size=3, padding=1), nn.ReLU(),
                          nn.MaxPool2d(2)]
            else:
                convs += [nn.Conv2d(in_ch, out_ch, kernel_size=3, stride=2, padding=1), nn.ReLU()]
            in_ch = out_ch
        convs.append(nn.Flatten())
        self.cnn = nn.Sequential(*convs)
        with th.no_grad():
            dummy = th.zeros(1, self.local_channels, spec.input_px, spec.input_px)
            self.cnn_map_dim = int(self.cnn(dummy).shape[1])
        self.cnn_head = nn.Sequential(nn.Linear(self.cnn_map_dim, spec.cnn_embed), nn.ReLU())
        self.context_cnn: nn.Module | None = None
        context_dim = 0
        if with_context:
            strided: list[nn.Module] = [
                nn.Conv2d(CONTEXT_CHANNELS, 16, kernel_size=5, stride=2, padding=2), nn.ReLU(),
                nn.Conv2d(16, 32, kernel_size=3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(32, 32, kernel_size=3, stride=2, padding=1), nn.ReLU()]
            # Each stride-2 layer halves the map (rounding up): a 32 px input is 4 × 4 already,
            # where average pooling to 4 × 4 divides every value by 1, so it is left out (the
            # same values and gradients without its passes; the layer has no weights, so the
            # saved state is the same either way).
            side = spec.input_px
            for _ in range(3):
                side = (side + 1) // 2
            pool: nn.Module = nn.Identity() if side == 4 else nn.AdaptiveAvgPool2d(4)
            self.context_cnn = nn.Sequential(
                *strided, pool, nn.Flatten(),
                nn.Linear(32 * 4 * 4, spec.context_embed), nn.ReLU())
            context_dim = spec.context_embed
        self.kinematics, kin_dim = _mlp(spec.kin_hidden, VECTOR_PER_DRONE)
        self.per_drone_dim = spec.cnn_embed + context_dim + kin_dim
        self.fleet_dim = self.n_drones * self.per_drone_dim
        self.fusion, _ = _mlp(spec.fusion_hidden, self.fleet_dim)

    def resample(self, image: th.Tensor) -> th.Tensor:
        """``(B, C·N, H, W)`` images resampled to ``spec.input_px`` (unchanged if already so).

        Every channel is resampled on its own, so resampling a batch ahead of time (as the
        behaviour cloning does with its demonstrations) gives the very values the forward pass
        would compute.
        """
        size = self.spec.input_px
        if tuple(image.shape[-2:]) == (size, size):
            return image
        # Antialiased (a triangle filter as wide as the scale factor) keeps a small target
        # visible as a fraction instead of dropping it; on uint8 input torch does it ten times
        # faster than converting to float first.
        return F.interpolate(image, size=(size, size), mode="bilinear", antialias=True,
                             align_corners=False)

    def input_space(self) -> gym.spaces.Dict:
        """The observation space of what the network reads: the observation's, with the image
        at the network's input size, ``(C·N, input_px, input_px)`` uint8 (the space of
        :meth:`resample_observation`'s output)."""
        image, vector = _check_space(self._observation_space)
        size = self.spec.input_px
        out: dict[str, gym.Space[Any]] = {
            "image": gym.spaces.Box(0, 255, (int(image.shape[0]), size, size), np.uint8),
            "vector": vector}
        if HINT_KEY in self._observation_space.spaces:  # type: ignore[attr-defined]
            out[HINT_KEY] = self._observation_space[HINT_KEY]  # type: ignore[index]
        return gym.spaces.Dict(out)

    def resample_observation(self, observations: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
        """A batch of observations with the image :meth:`resample`-d to the network's input
        size: the very input :meth:`forward` computes from ``observations``, so the result
        gives the same features (the vector is passed through)."""
        return {**observations, "image": self.resample(observations["image"])}

    def encode_drones(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        """Per-drone embeddings before fusion.

        Args:
            observations: ``image`` ``(B, C·N, H, W)`` uint8, or float holding the raw 0–255
                values (see ``image_scale``), and ``vector`` ``(B, 4·N)``.

        Returns:
            ``(B, N, per_drone_dim)`` float tensor.
        """
        image = self.resample(observations["image"])
        batch = image.shape[0]
        crops = image.reshape(batch * self.n_drones, self.channels_per_drone, *image.shape[-2:])
        scaled = crops.float() * self.image_scale
        parts = [self.cnn_head(self.cnn(scaled[:, :self.local_channels]))]
        if self.context_cnn is not None:
            parts.append(self.context_cnn(scaled[:, self.local_channels:]))
        parts.append(self.kinematics(
            observations["vector"].float().reshape(batch * self.n_drones, VECTOR_PER_DRONE)))
        return th.cat(parts, dim=1).reshape(batch, self.n_drones, self.per_drone_dim)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:  # type: ignore[override]
        """Fleet features ``(B, features_dim)`` from a batch of observations."""
        per_drone = self.encode_drones(observations)
        return self.fusion(per_drone.reshape(per_drone.shape[0], self.fleet_dim))


def _resolve_spec(arch: str | LateFusionSpec) -> LateFusionSpec:
    if isinstance(arch, LateFusionSpec):
        return arch
    if arch not in SPECS:
        raise ValueError(f"policy.arch: unknown architecture {arch!r}; expected one of "
                         f"{', '.join(SPECS)}")
    return SPECS[arch]


def _check_space(space: gym.Space) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    if not isinstance(space, gym.spaces.Dict) or set(space.spaces) - {HINT_KEY} != {"image",
                                                                                   "vector"}:
        raise ValueError(f"LateFusionExtractor: expected a Dict(image, vector[, hint]) space, "
                         f"got {space}")
    image, vector = space.spaces["image"], space.spaces["vector"]
    if not isinstance(image, gym.spaces.Box) or len(image.shape) != 3:
        raise ValueError(f"LateFusionExtractor: image must be a (C·N, H, W) Box, got {image}")
    if not isinstance(vector, gym.spaces.Box) or len(vector.shape) != 1:
        raise ValueError(f"LateFusionExtractor: vector must be a (4N,) Box, got {vector}")
    channels, values = int(image.shape[0]), int(vector.shape[0])
    if values % VECTOR_PER_DRONE or values == 0:
        raise ValueError(f"LateFusionExtractor: vector has {values} values, expected 4 per drone")
    n_drones = values // VECTOR_PER_DRONE
    allowed = (CHANNELS_PER_DRONE,
               CHANNELS_PER_DRONE + CONTEXT_LOCAL_CHANNELS + CONTEXT_CHANNELS)
    if channels not in tuple(n_drones * c for c in allowed):
        raise ValueError(f"LateFusionExtractor: image has {channels} channels for {n_drones} "
                         "drones, expected 4 per drone (7 with context channels)")
    return image, vector


class PrivilegedValueHead(nn.Module):
    """The value head of a privileged critic: the fleet features plus what only training knows.

    ``value = w · [latent, g(critic_state, vector)] + b``, where ``g`` is a two-layer ReLU MLP
    over the critic's extra input (mission time left, per-block coverage and undiscovered
    targets) and the observation's kinematic vector, so it can relate the blocks to the drones.

    Args:
        latent_dim: Size of the fleet features the heads read.
        extra_dim: Size of the critic state plus the vector (``critic_state_dim(B) + 4·N``).
        hidden: Width of ``g``'s layers.
    """

    def __init__(self, latent_dim: int, extra_dim: int, hidden: int = 128) -> None:
        super().__init__()
        self.extra = nn.Sequential(nn.Linear(extra_dim, hidden), nn.ReLU(),
                                   nn.Linear(hidden, hidden), nn.ReLU())
        self.out = nn.Linear(latent_dim + hidden, 1)

    def forward(self, latent: th.Tensor, extra: th.Tensor) -> th.Tensor:
        """``(B, 1)`` values from ``(B, latent_dim)`` features and ``(B, extra_dim)`` inputs."""
        return self.out(th.cat([latent, self.extra(extra)], dim=1))


class FleetPolicy(MultiInputActorCriticPolicy):
    """SB3's ``MultiInputActorCriticPolicy`` that hands the raw observation to the extractor,
    with an optional safety shield on the actions it samples.

    SB3 would convert the whole ``(4·N, 96, 96)`` image to float (and divide it by 255) before
    the extractor; :class:`LateFusionExtractor` downsamples the uint8 image first and scales the
    small result. Requires the shared extractor (``share_features_extractor=True``).

    Attributes:
        action_shield: None, or an object with ``filter(vector (B, 4N), actions (B, N)) ->
            (safe actions, overridden)`` (:class:`floodrl.sim.shield.SafetyShield`). When set,
            :meth:`forward` — what PPO's rollouts call — returns the *shielded* actions with
            their log-probabilities, so PPO learns from what was flown instead of from
            proposals a shield silently replaced. Not saved with the model; ``predict`` (test
            time) leaves actions unshielded, for the environment's own shield.
        hint_logit: 0, or ``β > 0`` for a **residual policy over a planner**: the observation
            has ``hint`` ``(batch, 3·N)`` (the planner's joint action, one-hot per drone,
            :mod:`floodrl.experiment.planner_hint`), the action logits are the action head's
            plus ``β · hint``, and the action head starts at zero, so the untrained policy's
            argmax is the planner's action.
        critic_blocks: 0, or ``B`` for a **privileged critic**: the value head is a
            :class:`PrivilegedValueHead` that also reads ``obs["critic"]`` ``(batch,
            critic_state_dim(B))`` (mission time left, per-block coverage and undiscovered
            targets of the whole map, which the training loop takes from the simulator). Only
            the value reads it: actions, their probabilities and ``predict`` need only the
            observation, so the agent flies without it.
    """

    action_shield: Any = None

    def __init__(self, *args: Any, critic_blocks: int = 0, hint_logit: float = 0.0,
                 **kwargs: Any) -> None:
        if critic_blocks < 0:
            raise ValueError(f"FleetPolicy: critic_blocks={critic_blocks} must be >= 0")
        if not hint_logit >= 0.0:
            raise ValueError(f"FleetPolicy: hint_logit={hint_logit} must be >= 0")
        self.critic_blocks = int(critic_blocks)  # read by _build, which the parent calls
        self.hint_logit = float(hint_logit)
        super().__init__(*args, **kwargs)
        if self.hint_logit and HINT_KEY not in self.observation_space.spaces:  # type: ignore[attr-defined]
            raise ValueError("FleetPolicy: hint_logit > 0 needs a 'hint' observation "
                             "(floodrl.experiment.planner_hint.hint_space)")

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["critic_blocks"] = self.critic_blocks
        data["hint_logit"] = self.hint_logit
        return data

    def _build(self, lr_schedule: Any) -> None:
        """SB3's networks; with ``critic_blocks`` the value head replaced by a
        :class:`PrivilegedValueHead` (made on a forked generator, so the rest of the run draws
        the same random numbers as without it), and the optimiser over all parameters."""
        super()._build(lr_schedule)
        if self.hint_logit:
            # The correction starts at zero: the untrained policy is the planner.
            with th.no_grad():
                for tensor in self.action_net.parameters():
                    tensor.zero_()
        if not self.critic_blocks:
            return
        vector = self.observation_space["vector"]  # type: ignore[index]
        extra = critic_state_dim(self.critic_blocks) + int(vector.shape[0])
        with th.random.fork_rng(devices=[]):
            self.value_net = PrivilegedValueHead(  # type: ignore[assignment]
                self.mlp_extractor.latent_dim_vf, extra)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _value(self, latent_vf: th.Tensor, obs: dict[str, th.Tensor]) -> th.Tensor:
        if not self.critic_blocks:
            return self.value_net(latent_vf)
        if "critic" not in obs:
            raise ValueError("FleetPolicy: a privileged critic's values need obs['critic'] "
                             "(the simulator's critic_state); acting does not")
        extra = th.cat([obs["critic"].float(), obs["vector"].float()], dim=1)
        return self.value_net(latent_vf, extra)

    def _distribution(self, latent_pi: th.Tensor, obs: dict[str, th.Tensor]) -> Any:
        """The action distribution: SB3's from the actor latent, plus ``β · hint`` on the
        logits of a residual policy."""
        if not self.hint_logit:
            return self._get_action_dist_from_latent(latent_pi)
        logits = self.action_net(latent_pi) + self.hint_logit * obs[HINT_KEY].float()
        return self.action_dist.proba_distribution(action_logits=logits)  # type: ignore[call-arg]

    def get_distribution(self, obs: dict[str, th.Tensor]) -> Any:  # type: ignore[override]
        """The action distribution of a batch (what ``predict`` samples or takes the mode of):
        SB3's, through SB3's preprocessing; with ``β · hint`` on the logits of a residual
        policy."""
        if not self.hint_logit:
            return super().get_distribution(obs)
        features = BasePolicy.extract_features(self, obs, self.pi_features_extractor)
        return self._distribution(self.mlp_extractor.forward_actor(features), obs)

    def evaluate_actions(self, obs: dict[str, th.Tensor],  # type: ignore[override]
                         actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """SB3's values, log-probabilities and entropy of ``actions``; values through
        :class:`PrivilegedValueHead` with ``critic_blocks``."""
        features = self.extract_features(obs)
        latent_pi, latent_vf = self.mlp_extractor(features)
        distribution = self._distribution(latent_pi, obs)
        log_prob = distribution.log_prob(actions)
        return self._value(latent_vf, obs), log_prob, distribution.entropy()

    def forward(self, obs: dict[str, th.Tensor],  # type: ignore[override]
                deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Actions, values and log-probabilities of a batch; shielded when a shield is set."""
        features = self.extract_features(obs)
        latent_pi, latent_vf = self.mlp_extractor(features)
        values = self._value(latent_vf, obs)
        distribution = self._distribution(latent_pi, obs)
        actions = distribution.get_actions(deterministic=deterministic)
        if self.action_shield is not None:
            safe, _ = self.action_shield.filter(obs["vector"].detach().cpu().numpy(),
                                                actions.detach().cpu().numpy())
            actions = th.as_tensor(np.asarray(safe), dtype=actions.dtype, device=actions.device)
        log_prob = distribution.log_prob(actions)
        actions = actions.reshape((-1, *self.action_space.shape))  # type: ignore[misc]
        return actions, values, log_prob

    def extract_features(  # type: ignore[override]
            self, obs: dict[str, th.Tensor],
            features_extractor: BaseFeaturesExtractor | None = None) -> th.Tensor:
        """Features of a batch of raw observations (no SB3 preprocessing)."""
        if not self.share_features_extractor:
            raise ValueError("FleetPolicy: needs share_features_extractor=True")
        extractor = self.features_extractor if features_extractor is None else features_extractor
        return extractor(obs)

    def predict_values(self, obs: dict[str, th.Tensor]) -> th.Tensor:  # type: ignore[override]
        """Value estimates, through the same raw-observation path as the actor."""
        latent_vf = self.mlp_extractor.forward_critic(self.extract_features(obs))
        return self._value(latent_vf, obs)
