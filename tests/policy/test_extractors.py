"""Shapes and weight sharing of the late-fusion extractors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.policy.extractors import PAPER_SPEC, LateFusionExtractor


def _space(n_drones: int = 3, crop: int = 96) -> gym.spaces.Dict:
    return gym.spaces.Dict({
        "image": gym.spaces.Box(0, 255, (4 * n_drones, crop, crop), np.uint8),
        "vector": gym.spaces.Box(-1.0, 1.0, (4 * n_drones,), np.float32),
    })


def _batch(batch: int, n_drones: int = 3, crop: int = 96) -> dict[str, th.Tensor]:
    gen = th.Generator().manual_seed(0)
    return {"image": 255 * th.rand(batch, 4 * n_drones, crop, crop, generator=gen),
            "vector": th.rand(batch, 4 * n_drones, generator=gen)}


def test_paper_extractor_has_the_papers_sizes() -> None:
    extractor = LateFusionExtractor(_space(), "paper")
    assert extractor.spec == PAPER_SPEC
    assert extractor.n_drones == 3
    assert extractor.cnn_map_dim == 256 * 6 * 6
    assert extractor.per_drone_dim == 512 + 64 == 576
    assert extractor.fleet_dim == 1728
    assert extractor.features_dim == 512
    with th.no_grad():
        per_drone = extractor.encode_drones(_batch(2))
        features = extractor(_batch(2))
    assert per_drone.shape == (2, 3, 576)
    assert features.shape == (2, 512)
    # The CNN part of a drone's embedding is 512 wide: 256 channels x 6 x 6 flattened into it.
    cnn_out = extractor.cnn(th.zeros(1, 4, 96, 96))
    assert cnn_out.shape == (1, 9216)
    assert extractor.cnn_head(cnn_out).shape == (1, 512)
    fusion_sizes = [m.out_features for m in extractor.fusion if isinstance(m, th.nn.Linear)]
    assert fusion_sizes == [1024, 512]
    assert extractor.fusion[0].in_features == 1728


def test_fast_extractor_shapes_and_size() -> None:
    fast = LateFusionExtractor(_space(), "fast")
    paper = LateFusionExtractor(_space(), "paper")
    with th.no_grad():
        assert fast(_batch(4)).shape == (4, fast.features_dim)
    n_fast = sum(p.numel() for p in fast.parameters())
    n_paper = sum(p.numel() for p in paper.parameters())
    assert n_fast * 10 < n_paper


@pytest.mark.parametrize("arch", ["paper", "fast"])
def test_weights_are_shared_across_drones(arch: str) -> None:
    extractor = LateFusionExtractor(_space(), arch)
    obs = _batch(2)
    order = [2, 0, 1]
    permuted = {
        "image": obs["image"].reshape(2, 3, 4, 96, 96)[:, order].reshape(2, 12, 96, 96),
        "vector": obs["vector"].reshape(2, 3, 4)[:, order].reshape(2, 12),
    }
    with th.no_grad():
        a = extractor.encode_drones(obs)
        b = extractor.encode_drones(permuted)
    th.testing.assert_close(a[:, order], b)


def test_uint8_and_float_inputs_agree() -> None:
    extractor = LateFusionExtractor(_space(), "fast")
    uint8 = th.randint(0, 256, (2, 12, 96, 96), dtype=th.uint8)
    scaled = LateFusionExtractor(_space(), "fast", image_scale=1.0)
    scaled.load_state_dict(extractor.state_dict())
    with th.no_grad():
        a = extractor({"image": uint8, "vector": th.zeros(2, 12)})
        b = extractor({"image": uint8.float(), "vector": th.zeros(2, 12)})
        c = scaled({"image": uint8.float() / 255.0, "vector": th.zeros(2, 12)})
    # The uint8 path rounds the downsampled image to whole levels: equal up to that rounding.
    th.testing.assert_close(a, b, atol=2e-2, rtol=0)
    th.testing.assert_close(b, c, atol=1e-5, rtol=1e-5)
    assert policy_kwargs("fast")["normalize_images"] is False


def test_a_small_target_survives_the_downsampling() -> None:
    extractor = LateFusionExtractor(_space(), "fast")
    image = th.zeros(1, 12, 96, 96, dtype=th.uint8)
    image[0, 2, 40:42, 40:42] = 255  # one 4 m building on the damage channel of drone 1
    crops = image.reshape(3, 4, 96, 96)
    small = th.nn.functional.interpolate(crops, size=(32, 32), mode="bilinear", antialias=True)
    assert extractor.spec.input_px == 32
    assert int(small[0, 2].max()) > 0 and int(small.sum()) > 0


def test_other_fleet_sizes_and_crops() -> None:
    extractor = LateFusionExtractor(_space(n_drones=2, crop=64), "fast")
    assert extractor.n_drones == 2
    with th.no_grad():
        assert extractor(_batch(3, n_drones=2, crop=64)).shape == (3, extractor.features_dim)


def test_bad_spaces_and_arch_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown architecture"):
        LateFusionExtractor(_space(), "huge")
    with pytest.raises(ValueError, match="4 per drone"):
        LateFusionExtractor(gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, (5, 96, 96), np.uint8),
            "vector": gym.spaces.Box(-1, 1, (4,), np.float32)}), "fast")
    with pytest.raises(ValueError, match="Dict"):
        LateFusionExtractor(gym.spaces.Box(0, 255, (12, 96, 96), np.uint8), "fast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="policy.arch"):
        policy_kwargs("huge")


class _ToyFleetEnv(gym.Env):  # type: ignore[type-arg]
    """Random observations in the fleet's spaces, for building SB3 policies."""

    observation_space = _space()
    action_space = gym.spaces.MultiDiscrete([3, 3, 3])

    def reset(self, *, seed=None, options=None):  # type: ignore[no-untyped-def]
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):  # type: ignore[no-untyped-def]
        return self.observation_space.sample(), 0.0, False, False, {}


@pytest.mark.parametrize("arch", ["paper", "fast"])
def test_ppo_policy_heads_read_the_fused_features(arch: str) -> None:
    model = PPO(FleetPolicy, DummyVecEnv([_ToyFleetEnv]), n_steps=8, batch_size=8,
                policy_kwargs=policy_kwargs(arch), device="cpu")
    extractor = model.policy.features_extractor
    assert isinstance(extractor, LateFusionExtractor)
    assert model.policy.action_net.in_features == extractor.features_dim
    assert model.policy.action_net.out_features == 9  # three heads of three actions
    assert model.policy.value_net.in_features == extractor.features_dim
    obs = _ToyFleetEnv.observation_space.sample()
    action, _ = model.predict({k: v[None] for k, v in obs.items()}, deterministic=True)
    assert action.shape == (1, 3)
    batch = {k: th.as_tensor(v[None]) for k, v in obs.items()}
    values = model.policy.predict_values(batch)
    _, values_fwd, _ = model.policy(batch)
    th.testing.assert_close(values, values_fwd)
    if arch == "fast":
        model.learn(16)  # a rollout and an update through the uint8 path


class _AlwaysStraight:
    """A stand-in shield that replaces every proposal by 'straight' (1)."""

    def filter(self, vector, actions):  # type: ignore[no-untyped-def]
        return np.ones_like(actions), np.ones(len(actions), bool)


def test_a_policy_shield_returns_the_flown_actions_and_their_log_probs() -> None:
    model = PPO(FleetPolicy, DummyVecEnv([_ToyFleetEnv]), n_steps=8, batch_size=8,
                policy_kwargs=policy_kwargs("fast"), device="cpu")
    policy = model.policy
    obs = {k: th.as_tensor(v[None]) for k, v in _ToyFleetEnv.observation_space.sample().items()}
    policy.action_shield = _AlwaysStraight()
    with th.no_grad():
        actions, _, log_prob = policy(obs)
        expected = policy.get_distribution(obs).log_prob(th.ones(1, 3, dtype=th.int64))
    assert actions.tolist() == [[1, 1, 1]]
    th.testing.assert_close(log_prob, expected, rtol=1e-4, atol=1e-5)
    model.learn(16)  # rollouts store the shielded actions
    assert (model.rollout_buffer.actions == 1).all()


def test_context_channels_add_a_second_shared_encoder() -> None:
    space = gym.spaces.Dict({
        "image": gym.spaces.Box(0, 255, (7 * 3, 96, 96), np.uint8),
        "vector": gym.spaces.Box(-1.0, 1.0, (4 * 3,), np.float32),
    })
    extractor = LateFusionExtractor(space, "fast")
    assert extractor.channels_per_drone == 7
    assert extractor.local_channels == 5
    assert extractor.context_cnn is not None
    assert extractor.per_drone_dim == 128 + 64 + 32
    gen = th.Generator().manual_seed(0)
    batch = {"image": 255 * th.rand(2, 21, 96, 96, generator=gen),
             "vector": th.rand(2, 12, generator=gen)}
    with th.no_grad():
        per_drone = extractor.encode_drones(batch)
        # Only the wide context channels changed: only the context part of the embedding moves.
        other = {"image": batch["image"].clone(), "vector": batch["vector"]}
        other["image"][:, 5:7] = 0.0
        moved = extractor.encode_drones(other)
        # The local prior goes to the first CNN.
        local = {"image": batch["image"].clone(), "vector": batch["vector"]}
        local["image"][:, 4] = 0.0
        moved_local = extractor.encode_drones(local)
    assert per_drone.shape == (2, 3, 224)
    assert th.equal(per_drone[:, 0, :128], moved[:, 0, :128])
    assert not th.equal(per_drone[:, 0, 128:192], moved[:, 0, 128:192])
    assert th.equal(per_drone[:, 1], moved[:, 1])
    assert not th.equal(per_drone[:, 0, :128], moved_local[:, 0, :128])
    assert th.equal(per_drone[:, 0, 128:192], moved_local[:, 0, 128:192])
    # The paper's network without context channels keeps its 576 per drone.
    assert LateFusionExtractor(_space(), "paper").per_drone_dim == 576


def test_image_channels_must_fit_the_drones() -> None:
    space = gym.spaces.Dict({
        "image": gym.spaces.Box(0, 255, (5 * 3, 32, 32), np.uint8),
        "vector": gym.spaces.Box(-1.0, 1.0, (4 * 3,), np.float32),
    })
    with pytest.raises(ValueError, match="15 channels for 3 drones"):
        LateFusionExtractor(space, "fast")


def _context_space(crop: int = 96) -> gym.spaces.Dict:
    return gym.spaces.Dict({
        "image": gym.spaces.Box(0, 255, (7 * 3, crop, crop), np.uint8),
        "vector": gym.spaces.Box(-1.0, 1.0, (4 * 3,), np.float32),
    })


def test_the_context_pool_is_left_out_only_where_it_is_the_identity() -> None:
    fast = LateFusionExtractor(_context_space(), "fast")  # 32 px: 32 -> 16 -> 8 -> 4
    paper = LateFusionExtractor(_context_space(), "paper")  # 96 px: 12 x 12, pooled to 4 x 4
    assert fast.context_cnn is not None and paper.context_cnn is not None
    assert isinstance(fast.context_cnn[6], th.nn.Identity)
    assert isinstance(paper.context_cnn[6], th.nn.AdaptiveAvgPool2d)
    # The same weights as with the pool (it has none): saved agents load either way.
    assert fast.state_dict().keys() == {
        *LateFusionExtractor(_context_space(), "fast").state_dict().keys()}
    gen = th.Generator().manual_seed(3)
    batch = {"image": th.randint(0, 256, (4, 21, 96, 96), dtype=th.uint8, generator=gen),
             "vector": th.rand(4, 12, generator=gen)}
    out = fast(batch)
    out.square().sum().backward()
    grads = [p.grad.clone() for p in fast.parameters() if p.grad is not None]
    fast.zero_grad()
    fast.context_cnn[6] = th.nn.AdaptiveAvgPool2d(4)
    pooled = fast(batch)
    pooled.square().sum().backward()
    assert th.equal(out, pooled)  # bit for bit, forward and backward
    assert all(th.equal(g, p.grad) for g, p in zip(grads, fast.parameters(), strict=True))


@pytest.mark.parametrize("arch", ["fast", "paper"])
def test_the_resampled_observation_gives_the_same_features(arch: str) -> None:
    extractor = LateFusionExtractor(_context_space(), arch)
    size = extractor.spec.input_px
    assert extractor.input_space()["image"].shape == (21, size, size)
    assert extractor.input_space()["image"].dtype == np.uint8
    assert extractor.input_space()["vector"] == _context_space()["vector"]
    gen = th.Generator().manual_seed(4)
    batch = {"image": th.randint(0, 256, (5, 21, 96, 96), dtype=th.uint8, generator=gen),
             "vector": th.rand(5, 12, generator=gen)}
    small = extractor.resample_observation(batch)
    assert small["image"].shape == (5, 21, size, size) and small["vector"] is batch["vector"]
    assert small["image"].dtype == th.uint8
    with th.no_grad():
        assert th.equal(extractor(small), extractor(batch))
        # A batch resampled row by row is the batch resampled at once (every channel alone).
        rows = th.cat([extractor.resample(batch["image"][i:i + 1]) for i in range(5)])
    assert th.equal(rows, small["image"])
