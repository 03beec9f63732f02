"""The forecaster and its training: block shapes, the loss by hand, overfitting, data-parallel
equivalence, exact resumption, determinism, signals and non-finite losses."""

import dataclasses
import functools
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import TINY
from flax import nnx

from dogm_jax.config import ExperimentConfig, TrainConfig
from dogm_jax.data.loader import SequenceDataset
from dogm_jax.errors import ConfigError
from dogm_jax.models import layers, losses
from dogm_jax.models.forecaster import Forecaster, ForecasterConfig
from dogm_jax.train import step as steps
from dogm_jax.train.checkpoint import Checkpointer
from dogm_jax.train.loop import NonFiniteLossError, restore_trained, train
from experiments.configs import notebook

TINY_MODEL = notebook.get_config("tiny").model


def random_batch(rng, batch=2, size=32, density=0.1):
    return {
        "x": rng.uniform(size=(batch, 10, size, size, 4)).astype(np.float32),
        "map": rng.uniform(size=(batch, size, size, 3)).astype(np.float32),
        "y": (rng.uniform(size=(batch, 6, size, size, 1)) < density).astype(np.float32),
        "index": np.arange(batch, dtype=np.int64),
    }


@pytest.mark.slow
def test_block_shapes():
    rngs = nnx.Rngs(0)
    x = jnp.ones((2, 32, 32, 4))
    features = layers.Encoder(4, (8, 16), (2, 2), rngs=rngs)(x)
    assert features.shape == (2, 8, 8, 16)
    assert layers.Decoder(16, (16, 8), (2, 2), rngs=rngs)(features).shape == (2, 32, 32, 1)
    cell = layers.ConvLSTMCell(16, 12, rngs=rngs)
    h, (h2, c) = cell(features, cell.initial_state(features[..., :12]))
    assert h.shape == c.shape == (2, 8, 8, 12) and jnp.array_equal(h, h2)
    assert layers.SpatialGRU(5, 12, rngs=rngs)(jnp.ones((2, 8, 8, 5)), h).shape == (2, 8, 8, 12)
    assert layers.Bottleneck(12, 6, downsample=True, rngs=rngs)(h).shape == (2, 4, 4, 6)
    assert layers.Bottleneck(12, rngs=rngs)(h).shape == (2, 8, 8, 12)
    mu, log_sigma = layers.DistributionModule(12, 8, num_downsample=2, rngs=rngs)(h)
    assert mu.shape == log_sigma.shape == (2, 8) and float(jnp.abs(log_sigma).max()) <= 5.0
    model = Forecaster(TINY_MODEL, rngs=rngs)
    batch = random_batch(np.random.default_rng(0))
    out = model(batch["x"], batch["map"], batch["y"], mode="train", noise=jnp.zeros((2, 8)))
    assert out["logits"].shape == (2, 6, 32, 32, 1)
    assert out["future_mu"].shape == out["present_mu"].shape == (2, 8)
    # The ablation switches change the inputs the model reads.
    no_map = Forecaster(dataclasses.replace(TINY_MODEL, use_map=False, use_semantics=False), rngs=nnx.Rngs(0))
    assert not hasattr(no_map, "map_encoder") and no_map.encoder.layers[0].conv.in_features == 3
    assert no_map(batch["x"], batch["map"], mode="mean")["logits"].shape == (2, 6, 32, 32, 1)
    with pytest.raises(ValueError, match="divisible"):
        ForecasterConfig.quick(grid_size=30)


@pytest.mark.slow
def test_fast_layer_forms_compute_the_reference_layers():
    """The train step's faster forms are the same functions: `layers.UpConv` (stride 2 as a
    sub-pixel conv) against `nnx.ConvTranspose` from the same parameters, values and kernel
    gradients; `ConvLSTMCell.sequence` / `SpatialGRU.sequence` (the inputs' share of the gate
    convs batched over time) against stepping the cells."""
    x = jax.random.normal(jax.random.key(0), (3, 6, 4, 5))
    for stride, bias in ((2, False), (2, True), (1, False)):
        ours = layers.UpConv(5, 7, (3, 3), strides=(stride, stride), padding="SAME", use_bias=bias, rngs=nnx.Rngs(1))
        reference = nnx.ConvTranspose(5, 7, (3, 3), strides=(stride, stride), padding="SAME", use_bias=bias, rngs=nnx.Rngs(1))
        if bias:  # a nonzero bias, so that adding it is tested
            ours.bias[...] = reference.bias[...] = jnp.arange(7.0)
        assert jnp.array_equal(ours.kernel[...], reference.kernel[...])
        assert ours(x).shape == reference(x).shape == (3, 6 * stride, 4 * stride, 7)
        np.testing.assert_allclose(ours(x), reference(x), atol=2e-6)
    kernel = reference.kernel[...]
    grad = lambda f: jax.grad(lambda k: jnp.sum(jnp.sin(f(x, k))))(jnp.tile(kernel[..., :1], (1, 1, 1, 7)))
    np.testing.assert_allclose(grad(layers.conv_transpose_stride2), grad(lambda v, k: jax.lax.conv_transpose(v, k, (2, 2), "SAME")),
                               atol=5e-5)

    frames = jax.random.normal(jax.random.key(1), (2, 5, 8, 8, 6))
    cell = layers.ConvLSTMCell(6, 4, rngs=nnx.Rngs(2))
    state, stepped = cell.initial_state(frames[:, 0]), []
    for i in range(5):
        h, state = cell(frames[:, i], state)
        stepped.append(h)
    np.testing.assert_allclose(cell.sequence(frames), jnp.stack(stepped, 1), atol=1e-6)
    gru = layers.SpatialGRU(6, 8, rngs=nnx.Rngs(3))
    h0 = jax.random.normal(jax.random.key(2), (2, 8, 8, 8))
    h, stepped = h0, []
    for i in range(5):
        h = gru(frames[:, i], h)
        stepped.append(h)
    np.testing.assert_allclose(gru.sequence(frames, h0), jnp.stack(stepped, 1), atol=2e-6)


def test_sampled_futures_differ_and_the_mean_is_deterministic():
    model = Forecaster(TINY_MODEL, rngs=nnx.Rngs(1))
    batch = random_batch(np.random.default_rng(1))
    a = model(batch["x"], batch["map"], mode="mean")["logits"]
    b = model(batch["x"], batch["map"], mode="mean")["logits"]
    assert jnp.array_equal(a, b)
    from dogm_jax.models.forecaster import sample_futures

    futures = sample_futures(model, batch["x"], batch["map"], jax.random.key(0), 3)
    assert futures.shape == (3, 2, 6, 32, 32, 1)
    assert float(jnp.abs(futures[0] - futures[1]).max()) > 0


def test_loss_matches_a_hand_computation_and_kl_is_non_negative():
    logits = np.array([[2.0, -1.0], [0.5, -3.0]], np.float32)
    targets = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    sig = 1 / (1 + np.exp(-logits))
    by_hand = -np.mean(5.0 * targets * np.log(sig) + (1 - targets) * np.log(1 - sig))
    assert float(losses.weighted_bce(jnp.asarray(logits), jnp.asarray(targets), 5.0)) == pytest.approx(by_hand, rel=1e-5)
    mu_f, ls_f, mu_p, ls_p = (np.array([[0.3, -0.2]]), np.array([[0.1, -0.5]]), np.array([[0.0, 0.4]]), np.array([[0.2, 0.0]]))
    kl_hand = np.sum(ls_p - ls_f - 0.5 + (np.exp(2 * ls_f) + (mu_f - mu_p) ** 2) / (2 * np.exp(2 * ls_p)))
    assert float(losses.gaussian_kl(mu_f, ls_f, mu_p, ls_p)) == pytest.approx(kl_hand, rel=1e-5)
    outputs = {"logits": jnp.asarray(logits), "future_mu": mu_f, "future_log_sigma": ls_f, "present_mu": mu_p, "present_log_sigma": ls_p}
    total, parts = losses.forecast_loss(outputs, targets, pos_weight=5.0, lambda_bce=1.0, lambda_kl=0.005)
    assert float(total) == pytest.approx(by_hand + 0.005 * kl_hand, rel=1e-5)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b, c, d = (rng.normal(size=(4, 8)) for _ in range(4))
        assert float(losses.gaussian_kl(a, b, c, d)) >= 0
    assert float(losses.gaussian_kl(a, b, a, b)) == pytest.approx(0.0, abs=1e-6)

    # The weighted BCE's optimum for a cell occupied with probability p is 5p / (5p + 1 - p);
    # unweight_probability maps it back to p.
    p_true = np.linspace(0.0, 1.0, 11)
    q_opt = np.asarray([min(np.linspace(1e-4, 1 - 1e-4, 20001), key=lambda q: -(5 * p * np.log(q) + (1 - p) * np.log(1 - q)))
                        for p in p_true[1:-1]])
    np.testing.assert_allclose(q_opt, 5 * p_true[1:-1] / (5 * p_true[1:-1] + 1 - p_true[1:-1]), atol=1e-4)
    np.testing.assert_allclose(losses.unweight_probability(q_opt, 5.0), p_true[1:-1], atol=1e-3)

    # Free bits: each dimension's KL counts as at least that many nats in the loss; the reported
    # KL stays the plain one, and the gradient of a dimension under the floor is 0.
    per_dim = np.ravel(ls_p - ls_f - 0.5 + (np.exp(2 * ls_f) + (mu_f - mu_p) ** 2) / (2 * np.exp(2 * ls_p)))
    floor = (per_dim.min() + per_dim.max()) / 2  # one dimension under it, one above
    total_fb, parts_fb = losses.forecast_loss(outputs, targets, pos_weight=5.0, lambda_bce=1.0, lambda_kl=0.005,
                                              kl_free_bits=float(floor))
    assert float(total_fb) == pytest.approx(by_hand + 0.005 * (floor + per_dim.max()), rel=1e-5)
    assert float(parts_fb["kl"]) == pytest.approx(kl_hand, rel=1e-5)
    low = int(np.argmin(per_dim))
    grad = jax.grad(lambda mu: losses.forecast_loss({**outputs, "future_mu": mu}, targets, kl_free_bits=float(floor))[0])(
        jnp.asarray(mu_f, jnp.float32))
    assert float(grad[0, low]) == 0.0 and float(grad[0, 1 - low]) != 0.0


@pytest.mark.slow
def test_kl_warmup_ramps_the_kl_weight_inside_the_train_step():
    config = steps.LossConfig(lambda_kl=0.01, kl_warmup_steps=4)
    assert [float(config.at_step(s).lambda_kl) for s in (0, 1, 2, 4, 9)] == pytest.approx([0.0, 0.0025, 0.005, 0.01, 0.01])
    assert steps.LossConfig(lambda_kl=0.01).at_step(0) == steps.LossConfig(lambda_kl=0.01)  # no warm-up: unchanged
    # The train step uses the weight of its own step: its loss is the BCE alone at step 0 of the
    # warm-up, BCE + lambda_k KL once the warm-up is over.
    graphdef, state = steps.create_state(TINY_MODEL, optax.sgd(1e-2), seed=0)
    train_step = jax.jit(functools.partial(steps.train_step, graphdef=graphdef, tx=optax.sgd(1e-2), model_config=TINY_MODEL,
                                           loss_config=config))
    batch = random_batch(np.random.default_rng(5), batch=2, density=0.05)
    for at, weight in ((0, 0.0), (2, 0.005), (4, 0.01)):
        metrics = train_step(state._replace(step=jnp.asarray(at, jnp.int32)), batch)[1]
        assert float(metrics["kl"]) > 0
        assert float(metrics["loss"]) == pytest.approx(float(metrics["bce"]) + weight * float(metrics["kl"]), rel=1e-6, abs=1e-9)


def test_gradients_are_finite_and_a_tiny_batch_is_overfit():
    tx = optax.adam(3e-3)
    graphdef, state = steps.create_state(TINY_MODEL, tx, seed=0)
    batch = random_batch(np.random.default_rng(2), batch=2, density=0.05)
    step = steps.jit_train_step(graphdef, tx, TINY_MODEL)
    first = None
    for _ in range(150):
        state, metrics = step(state, batch)
        if first is None:
            # The norm of the gradient tree is finite only if every gradient is (a NaN or an inf
            # in any leaf makes it non-finite), and positive only if some gradient is nonzero.
            # (Read from the jitted step: an eager jax.grad of the model took 64 s on this loaded CPU.)
            grad_norm = float(metrics["grad_norm"])
            assert np.isfinite(grad_norm) and grad_norm > 0, grad_norm
            first = float(metrics["loss"])
    last = float(metrics["loss"])
    print(f"overfit: loss {first:.4f} -> {last:.4f}")
    assert last < first / 5


@pytest.mark.slow
def test_same_seed_same_model_and_step():
    tx = optax.adam(1e-3)
    batch = random_batch(np.random.default_rng(3))
    results = []
    for seed in (0, 0, 1):
        graphdef, state = steps.create_state(TINY_MODEL, tx, seed=seed)
        state, metrics = steps.jit_train_step(graphdef, tx, TINY_MODEL)(state, batch)
        results.append((jax.tree.leaves(state.params), float(metrics["loss"])))
    assert results[0][1] == results[1][1]
    assert all(jnp.array_equal(a, b) for a, b in zip(results[0][0], results[1][0]))
    assert not all(jnp.array_equal(a, b) for a, b in zip(results[0][0], results[2][0]))


# Two CPU devices, and LLVM at -O0: three compiles of the train step and one step each, so the
# compiles are nearly all of the time; the three are compared in the same process.
DATA_PARALLEL_SCRIPT = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0"
    import jax, jax.numpy as jnp, numpy as np, optax
    from dogm_jax.models.forecaster import ForecasterConfig
    from dogm_jax.train import step as S
    cfg = ForecasterConfig.quick(grid_size=32, encoder_widths=(8, 16), lstm_channels=16, num_lstm=2, latent_dim=8,
                                 gru_layers=1, bottlenecks_per_gru=1, distribution_downsample=1)
    # SGD: Adam's first step is lr * sign(g) on parameters whose gradient is ~0, so float noise in
    # a near-zero gradient would flip a parameter by lr; SGD shows the gradients themselves agree.
    tx = optax.sgd(0.1)
    graphdef, state = S.create_state(cfg, tx, 0)
    rng = np.random.default_rng(0)
    B = 4
    batch = {"x": rng.uniform(size=(B, 10, 32, 32, 4)).astype(np.float32),
             "map": rng.uniform(size=(B, 32, 32, 3)).astype(np.float32),
             "y": (rng.uniform(size=(B, 6, 32, 32, 1)) > 0.9).astype(np.float32),
             "index": np.arange(B, dtype=np.int64) + 10}
    assert jax.device_count() == 2
    single, m1 = S.jit_train_step(graphdef, tx, cfg)(jax.tree.map(jnp.copy, state), batch)
    replicated = jax.tree.map(lambda a: jnp.stack([a, a]), state)
    split = jax.tree.map(lambda a: a.reshape((2, B // 2) + a.shape[1:]), batch)
    pmapped, m2 = S.pmap_train_step(graphdef, tx, cfg)(replicated, split)
    mesh = S.data_mesh()
    sharded, m3 = S.sharded_train_step(graphdef, tx, cfg, mesh)(S.replicate(jax.tree.map(jnp.copy, state), mesh),
                                                                          S.shard_batch(batch, mesh))
    a = jax.tree.leaves(single.params)
    b = [x[0] for x in jax.tree.leaves(pmapped.params)]
    c = jax.tree.leaves(sharded.params)
    print("MAXDIFF", max(float(jnp.abs(x - y).max()) for x, y in zip(a, b)), max(float(jnp.abs(x - y).max()) for x, y in zip(a, c)))
    print("LOSS", float(m1["loss"]), float(m2["loss"][0]), float(m3["loss"]))
""")


@pytest.mark.slow
def test_pmap_sharded_jit_and_single_device_give_the_same_parameters():
    result = subprocess.run([sys.executable, "-c", DATA_PARALLEL_SCRIPT], capture_output=True, text=True,
                            cwd=pathlib.Path(__file__).parent.parent, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    line = next(text for text in result.stdout.splitlines() if text.startswith("MAXDIFF"))
    pmap_diff, sharded_diff = (float(v) for v in line.split()[1:])
    losses_line = next(text for text in result.stdout.splitlines() if text.startswith("LOSS")).split()[1:]
    print(line, losses_line)
    assert pmap_diff < 1e-5 and sharded_diff < 1e-5
    assert max(float(v) for v in losses_line) - min(float(v) for v in losses_line) < 1e-5


def experiment(dataset_root, **train_changes):
    train_config = TrainConfig(**{"batch_size": 2, "epochs": 8, "learning_rate": 1e-3, "log_every_steps": 1,
                                  "checkpoint_every_steps": 100, **train_changes})
    return ExperimentConfig(data=TINY, model=TINY_MODEL, train=train_config, dataset_dir=str(dataset_root))


def final_params(workdir, config):
    tx = optax.adam(1.0)  # only the structure matters for restoring
    _, state = steps.create_state(config.model, tx, config.train.seed)
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), state)
    checkpointer = Checkpointer(workdir)
    try:
        restored, record = checkpointer.restore(abstract)
    finally:
        checkpointer.close()
    return restored, record


def logged_losses(workdir):
    lines = (pathlib.Path(workdir) / "metrics.jsonl").read_text().splitlines()
    return {r["step"]: r["loss"] for r in map(json.loads, lines) if "loss" in r}


def trained_run(tiny_dataset, tmp_path_factory, steps: int) -> pathlib.Path:
    """The work directory of a run trained to its budget of ``steps``."""
    root, _ = tiny_dataset
    workdir = tmp_path_factory.mktemp(f"run-{steps}") / "run"
    assert train(experiment(root, max_steps=steps), workdir, log=lambda line: None)["step"] == steps
    return workdir


@pytest.fixture(scope="module")
def straight_run(tiny_dataset, tmp_path_factory):
    """A run trained straight to step 6 (read only: the reference of the resume tests)."""
    return trained_run(tiny_dataset, tmp_path_factory, 6)


@pytest.fixture(scope="module")
def four_step_run(tiny_dataset, tmp_path_factory):
    """A run stopped at its budget of 4 steps (copy it before changing it)."""
    return trained_run(tiny_dataset, tmp_path_factory, 4)


class _BatchesCalled(Exception):
    pass


@pytest.mark.parametrize("mirror", [False, True])
def test_the_loop_hands_the_mirror_augmentation_to_the_training_batches(tiny_dataset, tmp_path, monkeypatch, mirror):
    root, _ = tiny_dataset
    seen = []

    def batches(self, *args, **kwargs):  # stops the run at its first training batch
        seen.append((self.split, kwargs.get("mirror", False)))
        raise _BatchesCalled

    monkeypatch.setattr(SequenceDataset, "batches", batches)
    with pytest.raises(_BatchesCalled):
        train(experiment(root, augment_mirror=mirror), tmp_path / "run", log=lambda line: None)
    assert seen == [("train", mirror)]


@pytest.mark.slow
def test_stop_restore_continue_equals_training_straight(tiny_dataset, straight_run, tmp_path):
    root, _ = tiny_dataset
    straight = experiment(root, max_steps=6)
    part = tmp_path / "parts"
    assert train(experiment(root, max_steps=3), part, log=lambda line: None)["step"] == 3  # stopped
    assert train(experiment(root, max_steps=6), part, log=lambda line: None)["step"] == 6  # resumed
    a, record_a = final_params(straight_run, straight)
    b, record_b = final_params(part, straight)
    assert int(a.step) == int(b.step) == 6 and record_a["epoch"] == record_b["epoch"]
    assert all(jnp.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert logged_losses(straight_run) == logged_losses(part)


@pytest.mark.slow
def test_a_step_budget_takes_the_epochs_it_needs_and_is_never_cut_short(tiny_dataset, four_step_run, tmp_path):
    root, _ = tiny_dataset  # 1 step per epoch
    with pytest.raises(ConfigError, match="train.epochs 2 of 1 steps end the run at step 2: set train.epochs=none"):
        train(experiment(root, epochs=2, max_steps=4), tmp_path / "cut", log=lambda line: None)
    result = train(experiment(root, epochs=None, max_steps=4), tmp_path / "run", log=lambda line: None)
    assert (result["step"], result["epoch"], result["status"]) == (4, 4, "step budget reached")
    # epochs=None changes where the run may end, nothing else: the run with 8 epochs and 4 steps.
    a, _ = final_params(four_step_run, experiment(root, max_steps=4))
    b, _ = final_params(tmp_path / "run", experiment(root, max_steps=4))
    assert all(jnp.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.mark.slow
def test_a_decaying_schedule_is_not_trained_on_to_another_budget(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    train(experiment(root, epochs=None, max_steps=2, schedule="cosine"), tmp_path / "run", log=lambda line: None)
    with pytest.raises(ConfigError, match="cosine schedule over 2 steps, this budget spans 3"):
        train(experiment(root, epochs=None, max_steps=3, schedule="cosine"), tmp_path / "run", log=lambda line: None)


def test_sigint_saves_a_checkpoint_and_stops(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    config = experiment(root)

    def log(line):
        if " step 2 loss" in line:
            os.kill(os.getpid(), signal.SIGINT)

    result = train(config, tmp_path / "run", log=log)
    assert result["status"] == "stopped by SIGINT" and result["step"] == 2
    state, record = final_params(tmp_path / "run", config)
    # One step per epoch here: step 2 is epoch index 1, batch 0; the record points past it.
    assert int(state.step) == 2 and record["epoch"] == 1 and record["batch"] == 1


@pytest.mark.slow
def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tiny_dataset, tmp_path, monkeypatch):
    root, _ = tiny_dataset
    config = experiment(root, max_steps=2)
    train(config, tmp_path / "run", log=lambda line: None)
    from dogm_jax.data.loader import SequenceDataset

    original = SequenceDataset.batches

    def poisoned(self, *args, **kwargs):
        for batch in original(self, *args, **kwargs):
            batch["x"][:] = np.nan
            yield batch

    monkeypatch.setattr(SequenceDataset, "batches", poisoned)
    with pytest.raises(NonFiniteLossError, match="non-finite loss"):
        train(experiment(root, max_steps=4), tmp_path / "run", log=lambda line: None)
    state, _ = final_params(tmp_path / "run", config)
    assert int(state.step) == 2
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(state.params))


def read_event_scalars(directory) -> dict[str, list[tuple[int, float]]]:
    """The scalars of TensorBoard event files (TFRecord framing: length, crc, Event proto, crc)."""
    import struct

    from tensorboardX.proto import event_pb2

    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(pathlib.Path(directory).glob("events.out.tfevents.*")):
        data = path.read_bytes()
        offset = 0
        while offset < len(data):
            (length,) = struct.unpack("<Q", data[offset : offset + 8])
            event = event_pb2.Event.FromString(data[offset + 12 : offset + 12 + length])
            offset += 12 + length + 4
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


def test_checkpoint_restores_without_its_dataset_and_logs_reach_tensorboard(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    config = experiment(root, max_steps=4)  # 1 step per epoch; a budget at an epoch's end is validated too
    train(config, tmp_path / "run", log=lambda line: None)
    stored = json.loads((tmp_path / "run" / "config.json").read_text())
    assert stored == config.to_json()
    # Shared without the dataset: another path that holds nothing.
    elsewhere = dataclasses.replace(config, dataset_dir=str(tmp_path / "not-here"))
    graphdef, state, record = restore_trained(elsewhere, tmp_path / "run", "best")
    assert record["steps_per_epoch"] == 1 and 1 <= int(state.step) <= 4
    best_loss = min(r["val_loss"] for r in map(json.loads, (tmp_path / "run" / "metrics.jsonl").read_text().splitlines())
                    if "val_loss" in r)
    assert record["epoch"] == next(r["epoch"] for r in map(json.loads, (tmp_path / "run" / "metrics.jsonl").read_text().splitlines())
                                   if r.get("val_loss") == best_loss)
    # One manager: latest N and the best, nothing else.
    kept = sorted(int(p.name) for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit())
    assert kept == sorted({2, 3, 4} | {int(state.step)})
    scalars = read_event_scalars(tmp_path / "run" / "tensorboard")
    assert [step for step, _ in scalars["train/loss"]] == [1, 2, 3, 4]
    assert [step for step, _ in scalars["val_loss"]] == [1, 2, 3, 4] and "val_iou_mean" in scalars and "val_pr_auc_mean" in scalars
    logged = logged_losses(tmp_path / "run")
    assert [round(v, 5) for _, v in scalars["train/loss"]] == [round(logged[s], 5) for s in (1, 2, 3, 4)]


def test_models_name_the_argument_with_the_wrong_shape():
    model = Forecaster(TINY_MODEL, rngs=nnx.Rngs(0))
    batch = random_batch(np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"Forecaster: argument 'x' must have shape \(\*, 10, 32, 32, 4\), got \(2, 10, 32, 32, 3\)"):
        model(batch["x"][..., :3], batch["map"])
    with pytest.raises(ValueError, match=r"argument 'map_image' must have shape \(2, 32, 32, 3\), got \(2, 16, 16, 3\)"):
        model(batch["x"], batch["map"][:, :16, :16])
    from dogm_jax.models.ogm import OGMConfig, OGMPredictor

    ogm = OGMPredictor(OGMConfig.quick("predrnn", grid_size=32), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match=r"OGMPredictor: argument 'frames' must have shape \(\*, 10, 32, 32, 3\), got \(2, 10, 32, 32, 4\)"):
        ogm(batch["x"])


def damage_flip(path: pathlib.Path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def largest_file(step_dir: pathlib.Path) -> pathlib.Path:
    return max((p for p in step_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


@pytest.mark.parametrize("damage", ["flipped byte", "truncated", "metadata deleted"])
def test_a_damaged_latest_checkpoint_is_reported_and_the_newest_valid_one_used(tiny_dataset, four_step_run, straight_run,
                                                                            tmp_path, damage):
    root, _ = tiny_dataset
    config = experiment(root, max_steps=4)
    run = tmp_path / "run"
    shutil.copytree(four_step_run, run)
    step_dir = run / "checkpoints" / "4"
    if damage == "flipped byte":
        damage_flip(largest_file(step_dir))
    elif damage == "truncated":
        path = largest_file(step_dir)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        for path in step_dir.rglob("*METADATA*"):
            path.unlink()
    lines = []
    checkpointer = Checkpointer(run, log=lines.append)
    _, state = steps.create_state(config.model, optax.adam(1.0), 0)
    try:
        restored, record = checkpointer.restore(jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), state))
    finally:
        checkpointer.close()
    assert int(restored.step) == 3 and len(lines) == 1
    assert lines[0].startswith(f"checkpoint step 4 in {run / 'checkpoints'} is damaged: ") and "restored step 3 instead" in lines[0]
    # Training resumes from step 3 (the damaged step 4 is redone) and ends where a straight run ends.
    log = []
    train(experiment(root, max_steps=6), run, log=log.append)
    assert any("restored step 3 instead" in line for line in log) and any("resumed from step 3" in line for line in log)
    a, _ = final_params(run, config)
    b, _ = final_params(straight_run, config)
    assert all(jnp.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    steps_logged = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()
                    if "loss" in json.loads(line)]
    assert steps_logged == sorted(set(steps_logged)) == [1, 2, 3, 4, 5, 6]  # no step twice after the resume


def test_no_valid_checkpoint_is_a_clear_error(tiny_dataset, tmp_path):
    from dogm_jax.train.checkpoint import CheckpointError

    root, _ = tiny_dataset
    config = experiment(root, max_steps=2)
    train(config, tmp_path / "run", log=lambda line: None)
    for step_dir in (tmp_path / "run" / "checkpoints").iterdir():
        if step_dir.name.isdigit():
            damage_flip(largest_file(step_dir))
    with pytest.raises(CheckpointError, match=r"no valid checkpoint to restore \(latest\): step 2 .* damaged: .*; step 1 .*"
                                              r"damaged: .*Delete .* to start over"):
        train(experiment(root, max_steps=4), tmp_path / "run", log=lambda line: None)
