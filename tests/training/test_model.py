"""The state-space model, its free-energy loss and the trainer's checkpoints."""

import dataclasses
import json
import math
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import distributions as D

from training.data import SequenceDataset
from training.loss import free_energy
from training.model import Gaussian, ModelConfig, StateSpaceModel, kl_divergence
from training.trainer import CheckpointError, TrainConfig, load_model, preset, train


def test_analytic_kl_and_log_prob_match_torch_distributions():
    torch.manual_seed(0)
    q = Gaussian(torch.randn(5, 3), torch.rand(5, 3) + 0.1)
    p = Gaussian(torch.randn(5, 3), torch.rand(5, 3) + 0.1)
    expected = D.kl_divergence(
        D.Independent(D.Normal(q.mean, q.std), 1), D.Independent(D.Normal(p.mean, p.std), 1)
    )
    torch.testing.assert_close(kl_divergence(q, p), expected)
    value = torch.randn(5, 3)
    torch.testing.assert_close(q.log_prob(value), D.Normal(q.mean, q.std).log_prob(value).sum(-1))
    torch.testing.assert_close(q.entropy(), D.Normal(q.mean, q.std).entropy().sum(-1))


def _batch(directory, length, tmp_path, count=8):
    data = SequenceDataset(directory, length, cache_root=tmp_path)
    items = [data[i] for i in range(count)]
    return data, {k: torch.stack([item[k] for item in items]) for k in items[0]}


@pytest.mark.parametrize("kind", ["vector", "image", "recurrent"])
def test_gradients_reach_all_three_networks(kind, request, tmp_path):
    recurrent = kind == "recurrent"
    kind = "image" if recurrent else kind
    directory = request.getfixturevalue(f"{kind}_dataset")
    data, batch = _batch(directory, 5, tmp_path)
    model_config, _ = preset("debug", data.observation_space)
    if recurrent:
        model_config.recurrent_size = 8
    model = StateSpaceModel(data.observation_space, data.action_space, model_config)
    losses = free_energy(model, batch["observations"], batch["actions"], batch["mask"])
    losses["loss"].backward()
    parts = {
        "transition": ["transition_net", "transition_head"]
        + (["transition_cell"] if recurrent else []),
        "posterior": ["posterior_net", "posterior_head"] + (["encoder"] if kind == "image" else []),
        "likelihood": ["decoder"] if kind == "image" else ["likelihood_net", "likelihood_head"],
    }
    for name, modules in parts.items():
        for module in modules:
            grads = [p.grad for p in getattr(model, module).parameters()]
            assert grads and all(g is not None and g.abs().sum() > 0 for g in grads), (name, module)
    assert torch.isfinite(losses["kl"]) and torch.isfinite(losses["nll"])


def test_image_observations_of_any_size_are_resized_to_the_decoder_size():
    space = gym.spaces.Box(0, 255, (96, 96, 3), np.uint8)
    model = StateSpaceModel(space, gym.spaces.Discrete(3), ModelConfig(state_size=16))
    observations = torch.randint(0, 255, (2, 3, 96, 96, 3), dtype=torch.uint8)
    actions = torch.zeros(2, 3, 3)
    losses = free_energy(model, observations, actions)
    assert model.decode(torch.zeros(2, 16)).mean.shape == (2, 3, 64, 64)
    assert torch.isfinite(losses["loss"])


def test_wrong_shapes_give_clear_errors():
    model = StateSpaceModel(gym.spaces.Box(-1, 1, (2,), np.float32), gym.spaces.Discrete(2))
    with pytest.raises(ValueError, match=r"observations of shape \(3,\) do not match"):
        model.observe(torch.zeros(1, 4, 3), torch.zeros(1, 4, 2))
    with pytest.raises(ValueError, match="actions must be"):
        model.observe(torch.zeros(1, 4, 2), torch.zeros(1, 4, 5))
    with pytest.raises(TypeError, match="vectors or"):
        StateSpaceModel(gym.spaces.Box(0, 1, (4, 4), np.float32), gym.spaces.Discrete(2))


def test_loss_falls_on_a_tiny_synthetic_dataset_seen_without_info(vector_dataset, tmp_path):
    model_config, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    train_config.steps, train_config.log_every = 300, 50
    train(vector_dataset, tmp_path / "run", model_config, train_config, cache_root=tmp_path)
    import json

    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["loss"] < lines[0]["loss"] - 3
    assert {"kl", "nll", "sequences_per_second"} <= set(lines[-1])


def test_resume_is_bit_exact(vector_dataset, tmp_path):
    model_config, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    train_config.steps, train_config.checkpoint_every = 40, 1000
    train(vector_dataset, tmp_path / "straight", model_config, train_config, cache_root=tmp_path)
    train_config.steps = 20
    train(vector_dataset, tmp_path / "split", model_config, train_config, cache_root=tmp_path)
    train_config.steps = 40
    train(
        vector_dataset,
        tmp_path / "split",
        model_config,
        train_config,
        cache_root=tmp_path,
        resume=True,
    )
    space, actions = (
        SequenceDataset(vector_dataset, 5, cache_root=tmp_path).observation_space,
        gym.spaces.Discrete(2),
    )
    straight = load_model(tmp_path / "straight", space, actions).state_dict()
    split = load_model(tmp_path / "split", space, actions).state_dict()
    for key in straight:
        assert torch.equal(straight[key], split[key]), key
    import json

    def losses(run):
        return [
            {k: v for k, v in json.loads(line).items() if k in ("step", "loss", "kl", "nll")}
            for line in (tmp_path / run / "metrics.jsonl").read_text().splitlines()
        ]

    assert losses("split") == losses("straight")


def test_resume_refuses_changed_training_settings_and_keeps_the_run(vector_dataset, tmp_path):
    model_config, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    train_config.steps = 10
    run = tmp_path / "run"
    train(vector_dataset, run, model_config, train_config, cache_root=tmp_path)
    saved = {name: (run / name).read_bytes() for name in ("checkpoint.pt", "config.json")}
    for change in ({"seed": 1}, {"learning_rate": 1e-2}, {"absorbing": 2}, {"batch_size": 3}):
        changed = dataclasses.replace(train_config, steps=20, **change)
        with pytest.raises(CheckpointError, match=f"{next(iter(change))} was"):
            train(vector_dataset, run, model_config, changed, cache_root=tmp_path, resume=True)
        assert {name: (run / name).read_bytes() for name in saved} == saved
    cosine = dataclasses.replace(train_config, lr_schedule="cosine")
    train(vector_dataset, tmp_path / "cosine", model_config, cosine, cache_root=tmp_path)
    with pytest.raises(CheckpointError, match="steps was 10, now 20"):
        train(vector_dataset, tmp_path / "cosine", model_config,
              dataclasses.replace(cosine, steps=20), cache_root=tmp_path, resume=True)
    longer = dataclasses.replace(train_config, steps=20, log_every=5, minutes=5.0)
    assert train(vector_dataset, run, model_config, longer, cache_root=tmp_path,
                 resume=True)["step"] == 20


def _run_saved_without(dataset, tmp_path, config: str, field: str):
    """A 10-step debug run whose checkpoint's ``config`` lacks ``field``, as one saved before
    the field existed: (run, model config, train config)."""
    model_config, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    train_config.steps = 10
    run = tmp_path / "run"
    train(dataset, run, model_config, train_config, cache_root=tmp_path)
    payload = torch.load(run / "checkpoint.pt", weights_only=True)
    older = json.loads(payload[config])
    del older[field]
    payload[config] = json.dumps(older, sort_keys=True)
    torch.save(payload, run / "checkpoint.pt")
    return run, model_config, train_config


def test_a_run_saved_before_a_model_field_existed_resumes(vector_dataset, tmp_path):
    run, model_config, train_config = _run_saved_without(  # a field added on 2026-12-20
        vector_dataset, tmp_path, "model_config", "decoder_base_channels")
    train_config.steps = 20
    assert train(vector_dataset, run, model_config, train_config, cache_root=tmp_path,
                 resume=True)["step"] == 20
    with pytest.raises(CheckpointError, match="model configuration of the run"):
        train(vector_dataset, run, dataclasses.replace(model_config, state_size=5),
              dataclasses.replace(train_config, steps=30), cache_root=tmp_path, resume=True)


def test_a_training_setting_added_since_a_run_was_saved_is_held_to_its_default(
        vector_dataset, tmp_path):
    run, model_config, train_config = _run_saved_without(
        vector_dataset, tmp_path, "train_config", "clip_grad_norm")
    with pytest.raises(CheckpointError, match="clip_grad_norm was 0.0, now 1.0"):
        train(vector_dataset, run, model_config,
              dataclasses.replace(train_config, steps=20, clip_grad_norm=1.0),
              cache_root=tmp_path, resume=True)
    assert train(vector_dataset, run, model_config, dataclasses.replace(train_config, steps=20),
                 cache_root=tmp_path, resume=True)["step"] == 20


def test_a_resume_on_another_dataset_is_refused_before_it_is_decoded(
        vector_dataset, image_dataset, tmp_path, monkeypatch):
    from training import trainer

    model_config, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    train_config.steps = 10
    train(vector_dataset, tmp_path / "run", model_config, train_config, cache_root=tmp_path)
    shutil.copytree(vector_dataset, tmp_path / "other")
    metadata = tmp_path / "other" / "metadata.json"
    metadata.write_text(json.dumps({**json.loads(metadata.read_text()), "note": "another"}))

    def decoded(*args, **kwargs):
        raise AssertionError("the dataset was decoded before the resume was refused")

    monkeypatch.setattr(trainer, "SequenceDataset", decoded)
    with pytest.raises(CheckpointError, match="trained on dataset"):
        train(tmp_path / "other", tmp_path / "run", model_config,
              dataclasses.replace(train_config, steps=20), cache_root=tmp_path, resume=True)


@pytest.mark.parametrize("change, message", [
    ({"learning_rate": math.inf}, "learning_rate must be a finite number > 0"),
    ({"learning_rate": 0.0}, "learning_rate must be a finite number > 0"),
    ({"checkpoint_every": 0}, "checkpoint_every must be an integer >= 1"),
    ({"batch_size": 2.5}, "batch_size must be an integer >= 1"),
    ({"snapshot_every": -1}, "snapshot_every must be an integer >= 0"),
    ({"minutes": math.nan}, "minutes must be a finite number >= 0"),
])
def test_unusable_training_settings_are_refused_before_any_work(change, message, tmp_path):
    _, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    with pytest.raises(ValueError, match=message):
        TrainConfig(**{**train_config.to_json(), **change})
    for name, value in change.items():  # set one by one, as the CLI does
        setattr(train_config, name, value)
    model_config, _ = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    with pytest.raises(ValueError, match=message):
        train(tmp_path / "no-such-dataset", tmp_path / "run", model_config, train_config)
    assert not (tmp_path / "run").exists()


def test_a_head_read_straight_from_the_lstm_takes_its_width(tmp_path):
    space = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    model_config, _ = preset("paper", space, "testbed/WarehouseDiscrete-v0")
    model_config.recurrent_size = 64  # testbed train --recurrent-size 64 on the paper preset
    model = StateSpaceModel(space, gym.spaces.Discrete(3), model_config)
    assert model.transition(torch.zeros(2, model.state_dim), torch.zeros(2, 3)).mean.shape == (
        2, 128 + 2 * 64)


def test_overshooting_scores_each_start_rolled_open_loop_with_the_recorded_actions():
    from training.loss import LossOptions, open_loop_nll

    torch.manual_seed(0)
    model = StateSpaceModel(gym.spaces.Box(-1, 1, (2,)), gym.spaces.Discrete(3),
                            ModelConfig(state_size=3, hidden_size=8, hidden_layers=1))
    transition = model.transition
    model.transition = lambda s, a: Gaussian(transition(s, a).mean, torch.zeros(s.shape))
    observations = torch.randn(2, 9, 2)
    actions = torch.nn.functional.one_hot(torch.randint(3, (2, 9)), 3).float()
    mask = torch.ones(2, 9)
    mask[1, 6:] = 0  # a padded end
    rollout = model.observe(observations, actions)
    horizon, stride = 4, 3
    errors = {h: [] for h in range(1, horizon + 1)}
    for b in range(2):
        for t in range(0, 8, stride):
            state = rollout["states"][b, t][None]
            for h in range(1, horizon + 1):
                if t + h >= 9 or not mask[b, t + h]:
                    break
                state = model.transition(state, actions[b, t + h][None]).mean
                errors[h].append((model.likelihood(state).mean[0] - observations[b, t + h]) ** 2)
    expected = 0.0
    for squared in errors.values():  # each horizon: a Gaussian of its own mean squared error
        variance = torch.stack(squared).mean(0)
        expected += 0.5 * (torch.log(2 * math.pi * variance) + 1).sum().item() * len(squared)
    expected *= stride / (horizon * 2)
    assert open_loop_nll(model, rollout, actions, mask, horizon, stride).item() == (
        pytest.approx(expected, rel=1e-5))
    losses = free_energy(model, observations, actions, mask, LossOptions(overshooting=horizon))
    assert "overshooting" not in free_energy(model, observations, actions, mask)
    assert losses["overshooting"].requires_grad


def test_cosine_schedule_anneals_the_rate_to_zero_over_the_steps(vector_dataset, tmp_path):
    model_config, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    train_config.lr_schedule, train_config.steps, train_config.log_every = "cosine", 40, 10
    assert train_config.learning_rate_at(0) == train_config.learning_rate
    assert train_config.learning_rate_at(20) == pytest.approx(train_config.learning_rate / 2)
    assert train_config.learning_rate_at(40) == pytest.approx(0, abs=1e-12)
    train(vector_dataset, tmp_path / "run", model_config, train_config, cache_root=tmp_path)
    import json

    logged = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [line["learning_rate"] for line in logged] == pytest.approx(
        [train_config.learning_rate_at(line["step"] - 1) for line in logged])
    assert logged[-1]["learning_rate"] < logged[0]["learning_rate"] / 50
    with pytest.raises(ValueError, match="lr_schedule must be one of constant, cosine"):
        type(train_config)(lr_schedule="linear")


def test_gradient_clipping_bounds_what_the_optimiser_sees_and_logs_the_raw_norm(
        vector_dataset, tmp_path, monkeypatch):
    import json

    model_config, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    train_config.steps, train_config.log_every = 6, 1
    seen = []
    step = torch.optim.Adam.step

    def recording_step(self, *args, **kwargs):
        grads = [p.grad for group in self.param_groups for p in group["params"]
                 if p.grad is not None]
        seen.append(float(torch.linalg.vector_norm(torch.stack(
            [torch.linalg.vector_norm(g) for g in grads]))))
        return step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", recording_step)
    train(vector_dataset, tmp_path / "free", model_config, train_config, cache_root=tmp_path)
    free = [json.loads(x)["grad_norm"] for x in
            (tmp_path / "free" / "metrics.jsonl").read_text().splitlines()]
    assert seen == pytest.approx(free)  # unclipped, the optimiser sees the logged norm
    bound = min(free) / 2
    train_config.clip_grad_norm = bound
    seen.clear()
    train(vector_dataset, tmp_path / "clipped", model_config, train_config, cache_root=tmp_path)
    assert max(seen) == pytest.approx(bound, rel=1e-4)
    raw = json.loads((tmp_path / "clipped" / "metrics.jsonl").read_text().splitlines()[0])
    assert raw["grad_norm"] == pytest.approx(free[0])  # the norm before clipping
    with pytest.raises(ValueError, match="clip_grad_norm must be a finite number >= 0"):
        type(train_config)(clip_grad_norm=-1.0)


def test_checkpoints_of_other_shapes_or_runs_are_refused(vector_dataset, image_dataset, tmp_path):
    model_config, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    train_config.steps = 5
    train(vector_dataset, tmp_path / "run", model_config, train_config, cache_root=tmp_path)
    with pytest.raises(CheckpointError, match="already holds a run"):
        train(vector_dataset, tmp_path / "run", model_config, train_config, cache_root=tmp_path)
    with pytest.raises(CheckpointError, match="other spaces"):
        image_config, _ = preset("debug", gym.spaces.Box(0, 255, (16, 16, 3), np.uint8))
        train(
            image_dataset,
            tmp_path / "run",
            image_config,
            train_config,
            cache_root=tmp_path,
            resume=True,
        )
    with pytest.raises(CheckpointError, match="trained on observations of shape"):
        load_model(
            tmp_path / "run", gym.spaces.Box(-1, 1, (3,), np.float32), gym.spaces.Discrete(2)
        )
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_model(
            tmp_path / "bad", gym.spaces.Box(-1, 1, (1,), np.float32), gym.spaces.Discrete(2)
        )


def test_lstm_transition_keeps_a_deterministic_memory_in_the_state():
    space = gym.spaces.Box(-1, 1, (2,), np.float32)
    config = ModelConfig(state_size=3, hidden_size=16, hidden_layers=1, recurrent_size=5)
    model = StateSpaceModel(space, gym.spaces.Discrete(2), config)
    assert model.state_dim == 3 + 2 * 5
    torch.manual_seed(0)
    rollout = model.observe(torch.randn(2, 6, 2), torch.eye(2)[torch.randint(2, (2, 6))])
    prior, posterior = rollout["priors"][3], rollout["posteriors"][3]
    # the memory (h, c) is the same in prior and posterior and carries no KL
    torch.testing.assert_close(prior.mean[:, 3:], posterior.mean[:, 3:])
    assert torch.all(prior.std[:, 3:] == config.min_std)
    memory_kl = kl_divergence(Gaussian(posterior.mean[:, 3:], posterior.std[:, 3:]),
                              Gaussian(prior.mean[:, 3:], prior.std[:, 3:]))
    assert torch.allclose(memory_kl, torch.zeros(2), atol=1e-5)
    # the memory depends on the past: two histories that end alike give different states
    state = torch.zeros(1, model.state_dim)
    left = model.transition(model.transition(state, torch.tensor([[1.0, 0.0]])).mean,
                            torch.tensor([[0.0, 1.0]]))
    right = model.transition(model.transition(state, torch.tensor([[0.0, 1.0]])).mean,
                             torch.tensor([[0.0, 1.0]]))
    assert not torch.allclose(left.mean[:, 3:], right.mean[:, 3:])
    imagined = model.imagine(rollout["states"][:, -1], torch.zeros(2, 4, 2))
    assert imagined["states"].shape == (2, 4, model.state_dim)


def test_the_risk_of_an_lstm_model_is_measured_on_its_stochastic_state_only():
    """The memory's 2H coordinates spread only by the noise floor: in the KL they would
    outweigh the paper's state, so the preference's memory part must not move G."""
    from training.agent import discrete_policies
    from training.planner import Planner, PlannerConfig

    torch.manual_seed(0)
    config = ModelConfig(state_size=3, hidden_size=16, hidden_layers=1, recurrent_size=5)
    model = StateSpaceModel(gym.spaces.Box(-1, 1, (2,), np.float32), gym.spaces.Discrete(2),
                            config)
    assert model.risk_size == 3
    belief = torch.randn(16, model.state_dim)
    plans = []
    for memory in (0.0, 5.0):
        preference = Gaussian(torch.cat([torch.ones(3), torch.full((10,), memory)]),
                              torch.ones(13))
        planner = Planner(model, discrete_policies(2), preference,
                          PlannerConfig(horizon=3, depth=1, samples=16),
                          generator=torch.Generator().manual_seed(1))
        plans.append(planner.plan(belief))
    torch.testing.assert_close(plans[0].G, plans[1].G)
    assert plans[0].levels[0]["risk"].max() < 50  # 3 coordinates, not 13 at the noise floor


def test_an_imagined_episode_is_closer_to_it_after_training_and_reproducible(vector_dataset,
                                                                              image_dataset,
                                                                              tmp_path):
    import minari

    from training.evaluation import imagined_episode

    model_config, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    train_config.steps = 300
    train(vector_dataset, tmp_path / "run", model_config, train_config, cache_root=tmp_path)
    dataset = minari.MinariDataset(vector_dataset)
    trained = load_model(tmp_path / "run", dataset.observation_space, dataset.action_space)
    untrained = StateSpaceModel(dataset.observation_space, dataset.action_space, model_config)
    episode = next(dataset.iterate_episodes())
    observations, actions = episode.observations, episode.actions
    before = torch.get_rng_state()
    score = imagined_episode(trained, observations, actions, seed=3)
    assert torch.equal(torch.get_rng_state(), before)  # an agent's draws are not moved
    assert score == imagined_episode(trained, observations, actions, seed=3)
    assert score["steps"] == len(actions)
    assert score["mse"] < imagined_episode(untrained, observations, actions, seed=3)["mse"]
    with pytest.raises(ValueError, match="one observation more than actions"):
        imagined_episode(trained, observations[:-1], actions)
    images = minari.MinariDataset(image_dataset)
    image_model = StateSpaceModel(images.observation_space, images.action_space,
                                  preset("debug", images.observation_space)[0])
    frames = next(images.iterate_episodes())
    pixels = imagined_episode(image_model, frames.observations, frames.actions)
    assert pixels["steps"] == len(frames.actions)
    assert 0 < pixels["final_mse"] < np.inf and 0 < pixels["mse"] < np.inf


@pytest.mark.parametrize(("env_id", "state_size", "recurrent", "batch", "length", "base",
                          "posterior_layers"), [
    ("testbed/WarehouseDiscrete-v0", 128, 400, 128, 10, 128, 1),  # ARCHITECTURE.md, table A1
    ("testbed/RacingDiscrete-v0", 16, 0, 32, 15, 16, 2),
    (None, 16, 0, 32, 15, 16, 2),  # pixels of no named task: car racing's model
])
def test_the_paper_preset_of_pixels_follows_the_task(env_id, state_size, recurrent, batch,
                                                     length, base, posterior_layers):
    space = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    model_config, train_config = preset("paper", space, env_id)
    assert (model_config.state_size, model_config.recurrent_size) == (state_size, recurrent)
    assert (train_config.batch_size, train_config.sequence_length) == (batch, length)
    model = StateSpaceModel(space, gym.spaces.Discrete(3), model_config)
    assert model.state_dim == state_size + 2 * recurrent
    assert model.decoder.linear.out_features == base * 8 * 8  # table A1's likelihood linear
    # after the encoder and the concat: car racing's Linear 128 then Linear 2 x 16, the
    # warehouse robot's Linear 2 x 128 alone
    linears = [m for m in (*model.posterior_net.modules(), model.posterior_head.linear)
               if isinstance(m, torch.nn.Linear)]
    assert len(linears) == posterior_layers
    assert linears[-1].out_features == 2 * state_size
    images = model.decode(torch.zeros(2, model.state_dim)).mean
    assert images.shape[-3:] in ((3, 64, 64), (64, 64, 3))


def test_evaluating_a_model_is_seeded_and_keeps_the_callers_random_state(vector_dataset,
                                                                         tmp_path):
    from training.evaluation import evaluate

    model_config, train_config = preset("debug", gym.spaces.Box(-1, 1, (1,)))
    train_config.steps = 10
    train(vector_dataset, tmp_path / "run", model_config, train_config, cache_root=tmp_path)
    torch.manual_seed(123)
    before = torch.get_rng_state()
    first = evaluate(tmp_path / "run", vector_dataset, horizons=(1, 3))
    assert torch.equal(torch.get_rng_state(), before)
    torch.rand(7)  # whatever the caller drew does not change the result
    assert evaluate(tmp_path / "run", vector_dataset, horizons=(1, 3)) == first
    two = evaluate(tmp_path / "run", vector_dataset, horizons=(1,), max_episodes=2)
    assert two["episodes"] == {"probe_fit": 1, "held_out": 1}  # round(2 * 0.8) would hold none
    with pytest.raises(ValueError, match="in \\(0, 1\\); got 0"):
        evaluate(tmp_path / "run", vector_dataset, held_out=0)


def _bf16_capable() -> bool:
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


@pytest.mark.skipif(not _bf16_capable(), reason="needs a CPU with AVX-512 BF16 or AMX")
def test_bf16_training_tracks_fp32_on_pixels_and_is_recorded_in_the_run(image_dataset, tmp_path):
    """bf16 autocast: the same losses as float32 to within a few percent along a run (the
    densities are summed in float32), and the run folder says which precision trained it."""
    model_config, config = preset("debug", gym.spaces.Box(0, 255, (16, 16, 3), np.uint8))
    config = dataclasses.replace(config, steps=30, log_every=5)
    curves = {}
    for precision in ("fp32", "bf16"):
        run = tmp_path / precision
        train(image_dataset, run, model_config, dataclasses.replace(config, precision=precision),
              cache_root=tmp_path / "cache")
        curves[precision] = [json.loads(line)["loss"]
                             for line in (run / "metrics.jsonl").read_text().splitlines()]
        saved = json.loads((run / "config.json").read_text())["train"]
        assert saved["precision"] == precision
    fp32, bf16 = np.array(curves["fp32"]), np.array(curves["bf16"])
    assert np.all(np.isfinite(bf16)) and bf16[-1] < bf16[0]  # it learns
    assert np.all(np.abs(bf16 - fp32) <= 0.05 * np.abs(fp32)), (fp32, bf16)


def test_a_precision_the_device_cannot_run_is_refused_before_any_work(monkeypatch, tmp_path):
    from training import devices

    with pytest.raises(ValueError, match="precision must be one of fp32, bf16"):
        TrainConfig(precision="fp16")
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)
    with pytest.raises(ValueError, match="no AVX-512 BF16 or AMX.*use --precision fp32"):
        devices.check_precision("bf16", "cpu")
    with pytest.raises(ValueError, match="no AVX-512 BF16"):
        train(tmp_path / "no-data", tmp_path / "run", ModelConfig(),
              TrainConfig(precision="bf16"))
    assert not (tmp_path / "run").exists()


class _Steering:
    """s' = s + effect[a] (one-hot actions of Discrete(3)); a model that ignores actions has
    effect all zero."""

    def __init__(self, effect):
        import gymnasium as gym

        self.action_space = gym.spaces.Discrete(3)
        self.effect = torch.tensor(effect)

    def parameters(self):
        return iter(())

    def transition(self, state, action):
        from training.model import Gaussian

        mean = state + action @ self.effect[:, None]
        return Gaussian(mean, torch.ones_like(mean))


def test_action_effects_compare_held_actions_imagined_and_true():
    from training.evaluation import action_effects

    rng = np.random.default_rng(0)
    actions = np.repeat(rng.integers(0, 3, 30), 4)  # runs of 4 steps
    effect = np.array([0.0, 1.0, -1.0], np.float32)  # per step: forward, left, right
    truth = np.concatenate([[0.0], np.cumsum(effect[actions])])[:, None]
    means = truth.astype(np.float32)  # the posterior reads the state exactly
    episodes = [(means, actions, truth)]
    knows = action_effects(_Steering(effect), episodes, lambda x: x, ["offset"], hold=4)
    blind = action_effects(_Steering([0.0, 0.0, 0.0]), episodes, lambda x: x, ["offset"], hold=4)
    for action, change in (("0", 0.0), ("1", 4.0), ("2", -4.0)):
        assert knows["actions"][action]["offset"]["true"] == pytest.approx(change)
        assert knows["actions"][action]["offset"]["imagined"] == pytest.approx(change)
        assert blind["actions"][action]["offset"]["imagined"] == pytest.approx(0.0)
    assert knows["actions"]["1"]["windows"] >= 10
