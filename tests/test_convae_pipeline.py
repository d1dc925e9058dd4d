"""Images, data set generation, extraction, training and the planner API."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from controllers.training import dataset as dsmod
from controllers.convae.extract import (ExtractConfig, _support, blur, extract_relays, find_peaks, lloyd, prune,
                                        prune_best_first, window_max)
from controllers.convae.images import METERS_PER_PX, SIGMA_M, pixel_to_world, render, size_for_extent, usable_half_extent
from controllers.convae.model import ConvAE, ConvAEConfig, cpu_has_bf16, load_model, save_model
from controllers.training import train as trainmod
from controllers.training.train import DIHEDRAL, TrainConfig, batch_images, draw_rows, row_sampler, train
from controllers.planner import ConvAEPlanner, ExpertPlanner, allocate_relays
from sim.radio import ChannelModel, connected

CH = ChannelModel()
ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def test_render_blob_matches_closed_form():
    img = render(np.array([[0.0, 0.0]]), 128)
    assert img.shape == (128, 128) and img.max() <= 1.0
    # pixel centres next to the origin are ±0.625 m away in x and y
    assert img[63, 63] == pytest.approx(np.exp(-(2 * 0.625**2) / (2 * SIGMA_M**2)), rel=1e-5)
    # a blob at (+10 m, +20 m) peaks right of centre and above it (row index decreases with y)
    r, c = np.unravel_index(render(np.array([[10.0, 20.0]]), 128).argmax(), (128, 128))
    np.testing.assert_allclose(pixel_to_world(r, c, 128), [10.0, 20.0], atol=METERS_PER_PX)


def test_render_batch_with_padding_equals_single():
    a, b = np.array([[0.0, 0.0], [30.0, -5.0]]), np.array([[-12.0, 40.0]])
    batch = np.full((2, 2, 2), np.nan)
    batch[0], batch[1, :1] = a, b
    imgs = render(batch, 128)
    np.testing.assert_allclose(imgs[0], render(a, 128), atol=1e-6)
    np.testing.assert_allclose(imgs[1], render(b, 128), atol=1e-6)
    assert render(np.full((1, 3, 2), np.nan), 128).max() == 0.0


def test_sizes():
    assert usable_half_extent(256) == pytest.approx(153.6)
    assert size_for_extent(50.0) == 128 and size_for_extent(100.0) == 192 and size_for_extent(153.6) == 256


def test_dihedral_group():
    assert len({tuple(np.round(g, 6).ravel()) for g in DIHEDRAL}) == 8
    for g in DIHEDRAL:
        np.testing.assert_allclose(g @ g.T, np.eye(2), atol=1e-12)


def test_extraction_recovers_expert_relays():
    np.random.default_rng(0)
    cfg = dsmod.GenerateConfig(samples=12, image_size=128)
    ok = 0
    for i in range(12):
        s = dsmod.make_sample(0, i, cfg)
        rel = extract_relays(render(s["relay"], 128), s["task"], CH)
        ok += connected(np.vstack([s["task"], rel]), CH)
    assert ok >= 11
    assert len(find_peaks(np.zeros((128, 128)))[0]) == 0


OFF = np.array([0.3, 0.2])


def _ridge() -> np.ndarray:
    """A ridge along the x axis, brightest in the middle, fading out 50 m either side: (128, 128)."""
    x, y = np.moveaxis(pixel_to_world(*np.indices((128, 128)), 128) - OFF, -1, 0)
    return np.exp(-y**2 / (2 * SIGMA_M**2)) * np.clip(1.0 - (x / 50.0) ** 2, 0.0, None)


def _chain_team() -> np.ndarray:
    """Two task agents 4 hops of 21 m apart: three relays on the segment connect them, two cannot.
    (Off the pixel grid's symmetry axes, so that no peak is a tie of several pixels.)"""
    return np.array([[-42.0, 0.0], [42.0, 0.0]]) + OFF


def test_adaptive_count_admits_a_dim_peak_the_paper_count_drops():
    task = _chain_team()
    relays = np.array([[-21.0, 0.0], [0.0, 0.0], [21.0, 0.0]]) + OFF
    img = np.maximum.reduce([w * render(r[None], 128) for w, r in zip((1.0, 0.2, 1.0), relays)])
    paper = extract_relays(img, task, CH, ExtractConfig(connect=False))
    adaptive = extract_relays(img, task, CH)
    assert len(paper) == 2 and not connected(np.vstack([task, paper]), CH)
    assert len(adaptive) == 3 and connected(np.vstack([task, adaptive]), CH)
    np.testing.assert_allclose(np.sort(adaptive[:, 0]), relays[:, 0], atol=METERS_PER_PX)


def test_adaptive_count_spreads_lloyd_centres_along_a_ridge():
    """One bright peak on a ridge between the agents: more centres on the ridge connect the team,
    and every relay sits where the image is bright (nothing placed in the dark)."""
    task, img = _chain_team(), _ridge()
    assert len(find_peaks(img)[0]) == 1
    rel = extract_relays(img, task, CH)
    assert connected(np.vstack([task, rel]), CH) and 3 <= len(rel) <= 4
    rows, cols = np.round(63.5 - rel[:, 1] / METERS_PER_PX).astype(int), np.round(rel[:, 0] / METERS_PER_PX + 63.5).astype(int)
    assert (img[rows, cols] >= ExtractConfig().support * img.max()).all()
    # a team the image cannot connect (the ridge ends far short of the second agent) is left as the peaks give it
    far = np.array([[-42.0, 0.0], [150.0, 0.0]]) + OFF
    assert len(extract_relays(img, far, CH)) == len(extract_relays(img, far, CH, ExtractConfig(connect=False)))


def _on_lit_pixels(img: np.ndarray, rel: np.ndarray) -> bool:
    rows, cols = np.round(63.5 - rel[:, 1] / METERS_PER_PX).astype(int), np.round(rel[:, 0] / METERS_PER_PX + 63.5).astype(int)
    return bool((img[rows, cols] >= ExtractConfig().support * img.max()).all())


def test_bridging_connects_across_a_lit_gap_and_never_in_the_dark():
    """Without dimmer peaks or grown centres, the one peak on the ridge leaves both agents 42 m
    away; bridging puts relays on the ridge's lit pixels until the team connects."""
    task, img = _chain_team(), _ridge()
    counts_only = ExtractConfig(fallback_thresholds=(), grow=0, bridge=0)
    assert not connected(np.vstack([task, extract_relays(img, task, CH, counts_only)]), CH)
    assert ExtractConfig().bridge == 0  # opt-in
    rel = extract_relays(img, task, CH, ExtractConfig(fallback_thresholds=(), grow=0, bridge=12))
    assert connected(np.vstack([task, rel]), CH) and 2 <= len(rel) <= 4
    assert _on_lit_pixels(img, rel)
    # a dark gap (the ridge ends at 50 m, the agent is at 150 m) is not bridged
    far = np.array([[-42.0, 0.0], [150.0, 0.0]]) + OFF
    rel = extract_relays(img, far, CH, ExtractConfig(fallback_thresholds=(), grow=0, bridge=12))
    assert _on_lit_pixels(img, rel)
    assert len(rel) == len(extract_relays(img, far, CH, counts_only))


def test_lloyd_centres_two_blobs_at_their_centroids_from_a_poor_start():
    """Coverage (Cortés et al. 2004): two centres started between two blobs end on the blobs."""
    blobs = np.array([[-20.3, 5.2], [18.7, -9.6]])
    img = render(blobs, 128)
    start = np.array([[60.0, 62.0], [66.0, 64.0]])  # (row, col), both near the image centre
    got = pixel_to_world(*lloyd(img, start, ExtractConfig(lloyd_iters=30)).T, 128)
    got = got[np.argsort(got[:, 0])]
    np.testing.assert_allclose(got, blobs, atol=0.3)  # metres: a quarter pixel


def test_fast_filters_equal_scipys_bit_for_bit():
    """The extraction's blur and window maximum are scipy's gaussian_filter / maximum_filter
    (mode constant) without their per-call overhead: same arrays exactly, plateaus and edges
    included, so the peaks (and every number measured with scipy's) are unchanged."""
    from scipy.ndimage import gaussian_filter, maximum_filter

    rng = np.random.default_rng(3)
    imgs = [render(rng.uniform(-60, 60, (6, 2)), 128), rng.random((64, 128)).astype(np.float32),
            np.round(rng.random((128, 128)), 1).astype(np.float32), np.zeros((64, 64), np.float32)]
    for img in imgs:
        for sigma in (0.7, 1.0, 2.0):
            assert np.array_equal(blur(img, sigma), gaussian_filter(img.astype(np.float32), sigma))
        for size in (3, 4, 5):
            assert np.array_equal(window_max(img, size), maximum_filter(img, size=size, mode="constant"))


def test_lloyd_owner_is_the_nearest_centre_first_on_ties():
    rng = np.random.default_rng(4)
    img = render(rng.uniform(-60, 60, (8, 2)), 128)
    sup = _support(img, ExtractConfig())
    for c in (rng.uniform(0, 128, (7, 2)), np.array([[10.0, 10.0], [10.0, 10.0], [90.0, 40.0]]),
              rng.integers(0, 128, (5, 2)).astype(float)):
        owner = sup.owner(c)
        assert np.array_equal(owner, sup.owner_and_sq_dist(c)[0])
        d2 = ((sup.pix[:, None, :] - c[None]) ** 2).sum(-1)  # (P, K) float64
        assert np.all(d2[np.arange(len(owner)), owner] <= d2.min(1) + 1e-2)  # float32 scores: ~0.01 px²
    assert np.all(sup.owner(np.array([[10.0, 10.0], [10.0, 10.0]])) == 0)  # a duplicate centre owns nothing


def test_compiled_lloyd_gives_the_numpy_reference_bit_for_bit():
    """The numba loops and the NumPy arrays compute the same steps (nearest centre, first on ties;
    sums in pixel order), so extraction does not depend on whether numba is installed. Integer
    pixels and centres make exact ties common."""
    from controllers.convae.lloyd import _compiled, lloyd_numpy, lloyd_steps

    if _compiled() is None:
        pytest.skip("numba is not installed (or RELAYNET_NO_NUMBA is set)")
    rng = np.random.default_rng(11)
    for _ in range(60):
        p, k = int(rng.integers(1, 2000)), int(rng.integers(1, 14))
        rc_t = np.ascontiguousarray(rng.integers(0, 96, (2, p)).astype(float))
        w, c = rng.uniform(0.1, 1.0, p), rng.integers(0, 96, (k, 2)).astype(float)
        fixed = rng.random(k) < 0.2
        for iters, tol in ((8, 0.05), (3, 0.0), (1, 1e9)):
            assert np.array_equal(lloyd_steps(rc_t, w, c, fixed, iters, tol), lloyd_numpy(rc_t, w, c, fixed, iters, tol))
    assert np.array_equal(lloyd_steps(rc_t, w, c, None, 0, 0.05), c)  # no steps: the start


def test_lloyd_without_a_cache_folder_compiles_in_memory_or_falls_back(monkeypatch):
    """A read-only install (numba cannot write its cache) must not turn extraction into an error."""
    numba = pytest.importorskip("numba")
    from controllers.convae import lloyd

    real = numba.njit

    def no_cache(*args, **kwargs):
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function '_lloyd_loops': no locator available")
        return real(*args, **kwargs)

    monkeypatch.setattr(numba, "njit", no_cache)
    lloyd._compiled.cache_clear()
    try:
        assert lloyd._compiled() is not None
        monkeypatch.setattr(numba, "njit", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("no LLVM")))
        lloyd._compiled.cache_clear()
        assert lloyd._compiled() is None
        c = np.array([[1.0, 1.0]])
        assert np.array_equal(lloyd.lloyd_steps(np.zeros((2, 1)), np.ones(1), c, None, 3, 0.05), [[0.0, 0.0]])
    finally:
        lloyd._compiled.cache_clear()


def test_best_first_pruning_equals_a_one_subset_at_a_time_scan():
    """prune_best_first solves every "all but one" subset of a step in one stacked call: the same
    choices as solving them one by one, up to relays on one spot (exactly tied subsets, which a
    stacked and a single eigensolve may order differently in the last bit on some CPUs): the
    same relay positions kept."""
    from controllers.convae.extract import _subset_lambda2
    from sim.radio import CONNECTED_TOL, adjacency

    rng = np.random.default_rng(12)
    for _ in range(20):
        task = rng.uniform(-40, 40, (int(rng.integers(2, 6)), 2))
        relays = np.vstack([task[rng.integers(len(task), size=8)] * 0.5, rng.uniform(-40, 40, (4, 2))])
        a, n, keep = adjacency(np.vstack([task, relays]), CH), len(task), np.ones(len(relays), bool)
        if np.linalg.eigvalsh(np.diag(a.sum(1)) - a)[1] > CONNECTED_TOL:
            while keep.any():
                lams = [(_subset_lambda2(a, np.r_[np.arange(n), n + np.flatnonzero(keep & (np.arange(len(keep)) != k))]), k)
                        for k in np.flatnonzero(keep)]
                lam, k = max(lams, key=lambda t: (t[0], -t[1]))
                if lam <= CONNECTED_TOL:
                    break
                keep[k] = False
        got = prune_best_first(task, relays, CH)
        assert got.sum() == keep.sum()
        key = lambda xy: xy[np.lexsort(xy.T[::-1])]  # noqa: E731 (rows sorted: the kept positions as a set)
        np.testing.assert_allclose(key(relays[got]), key(relays[keep]), atol=1e-12)


def test_best_first_pruning_keeps_the_relay_that_carries_the_network():
    """One relay in the middle connects the pair alone; two off-axis relays connect it too. Greedy
    pruning that tries the middle one first keeps the two; best-first keeps the one."""
    task = np.array([[0.0, 0.0], [50.0, 0.0]])
    relays = np.array([[12.0, 5.0], [38.0, 5.0], [25.0, 0.0]])
    assert len(prune(task, relays, CH)) == 2
    kept = relays[prune_best_first(task, relays, CH)]
    np.testing.assert_allclose(kept, [[25.0, 0.0]])
    far = np.array([[0.0, 0.0], [200.0, 0.0]])  # not connected at all: nothing is removed
    assert prune_best_first(far, relays, CH).all()


def test_adaptive_count_is_invariant_to_agent_order():
    task, img = _chain_team(), _ridge()
    a, b = extract_relays(img, task, CH), extract_relays(img, task[::-1], CH)
    np.testing.assert_allclose(a[np.lexsort(a.T)], b[np.lexsort(b.T)], atol=1e-9)


def test_dataset_resume_equals_uninterrupted(tmp_path):
    """A generation killed mid-run and restarted gives the same shards as one run."""
    args = ["-m", "controllers.training.dataset", "generate", "--samples", "60", "--shard-size", "10",
            "--image-size", "128", "--workers", "1", "--seed", "7"]
    full, killed = tmp_path / "full", tmp_path / "killed"
    subprocess.run([PY, *args, "--out", str(full)], check=True, cwd=ROOT, capture_output=True)
    proc = subprocess.Popen([PY, *args, "--out", str(killed)], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(killed.glob("shard_*.npz"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_before = len(list(killed.glob("shard_*.npz")))
    assert 0 < n_before
    subprocess.run([PY, *args, "--out", str(killed)], check=True, cwd=ROOT, capture_output=True)
    a, b = dsmod.load(full), dsmod.load(killed)
    assert len(a) == len(b) == 60
    np.testing.assert_array_equal(a.task_xy, b.task_xy)
    np.testing.assert_array_equal(a.relay_xy, b.relay_xy)
    assert not list(killed.glob("*.tmp*"))
    # every stored team needs a relay, fits the image, and its expert relays connect it
    assert (a.n_relay > 0).all() and np.nanmax(np.abs(a.task_xy)) <= usable_half_extent(128)
    for i in range(0, 60, 7):
        team = np.vstack([a.task_xy[i, : a.n_task[i]], a.relay_xy[i, : a.n_relay[i]]])
        assert connected(team, CH)


def test_dataset_refuses_other_arguments(tmp_path):
    cfg = dsmod.GenerateConfig(samples=4, shard_size=2, image_size=128)
    dsmod.generate(tmp_path, cfg, workers=1, progress=False)
    with pytest.raises(ValueError, match="other arguments"):
        dsmod.generate(tmp_path, dsmod.GenerateConfig(samples=4, shard_size=2, image_size=128, seed=3), workers=1,
                       progress=False)
    # extending the same data set is allowed and keeps finished shards
    dsmod.generate(tmp_path, dsmod.GenerateConfig(samples=6, shard_size=2, image_size=128), workers=1, progress=False)
    assert len(dsmod.load(tmp_path)) == 6
    assert json.loads((tmp_path / "manifest.json").read_text())["samples"] == 6


def test_dataset_cli_errors(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    r = subprocess.run([PY, "-m", "controllers.training.dataset", "generate", "--samples", "2", "--out", str(ro / "x")],
                       cwd=ROOT, capture_output=True, text=True)
    if os.geteuid() != 0:  # root can write anywhere
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "cannot write" in r.stderr
    r = subprocess.run([PY, "-m", "controllers.training.dataset", "generate", "--samples", "2", "--image-size", "100",
                        "--out", str(tmp_path / "y")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().startswith("error:") and "Traceback" not in r.stderr
    missing = tmp_path / "missing"
    with pytest.raises(ValueError, match=f"generate --out {missing}"):  # the fix names the folder
        dsmod.load(missing)


def test_dataset_on_local_ray(tmp_path):
    pytest.importorskip("ray")
    cfg = dsmod.GenerateConfig(samples=6, shard_size=3, image_size=128, seed=5)
    dsmod.generate(tmp_path / "ray", cfg, use_ray=True, progress=False)
    dsmod.generate(tmp_path / "local", cfg, workers=1, progress=False)
    np.testing.assert_array_equal(dsmod.load(tmp_path / "ray").relay_xy, dsmod.load(tmp_path / "local").relay_xy)


def test_model_is_fully_convolutional_and_paper_sized():
    paper = ConvAE(ConvAEConfig(width=128, skip=False))
    assert sum(p.numel() for p in paper.parameters()) == 4_212_097
    net = ConvAE(ConvAEConfig(width=8))
    for s in (64, 128, 192):
        assert net(torch.zeros(1, 1, s, s)).shape == (1, 1, s, s)


def test_model_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="retrain"):
        load_model(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="corrupt"):
        ConvAEPlanner.load(bad)
    save_model(tmp_path / "ok.pt", ConvAE(ConvAEConfig(width=8)), {"note": "x"})
    model, meta = load_model(tmp_path / "ok.pt")
    assert meta == {"note": "x"} and model.cfg.width == 8


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    dsmod.generate(out, dsmod.GenerateConfig(samples=40, shard_size=20, image_size=128, seed=11), workers=1,
                   progress=False)
    return out


def test_training_steps_one_by_one(tiny_data, tmp_path):
    """The named steps of `train`: a state checkpointed after k steps and restored takes the same
    next step as the one that kept going (weights, optimizer, sampler), and `finish` writes a
    model file that records the steps."""
    cfg = TrainConfig(width=8, batch=4, epochs=2.0, bf16="off", warmup_steps=1)
    torch.manual_seed(cfg.seed)
    run = tmp_path / "steps"
    assert trainmod.open_run(run, resume=False) is None
    data = trainmod.setup_data([tiny_data], cfg)
    assert len(data.val_rows) >= 1 and not set(data.val_rows) & set(data.train_rows)
    state = trainmod.restore(cfg, None)
    clock = trainmod.Clock(state)
    losses = [trainmod.train_step(state, data, state.model, 1e-3, False) for _ in range(3)]
    assert state.step == 3 and all(np.isfinite(losses))
    trainmod.checkpoint(run / "last.pt", state, clock)
    with pytest.raises(ValueError, match="already holds a run"):
        trainmod.open_run(run, resume=False)
    twin = trainmod.restore(cfg, trainmod.open_run(run, resume=True))
    assert twin.step == 3
    a = trainmod.train_step(state, data, state.model, 1e-3, False)
    b = trainmod.train_step(twin, data, twin.model, 1e-3, False)
    assert a == b
    for p, q in zip(state.model.parameters(), twin.model.parameters()):
        assert torch.equal(p, q)
    final = trainmod.finish(run, twin, data, trainmod.Clock(twin), total_steps=10, use_bf16=False)
    assert load_model(final)[1]["steps"] == 4


def test_training_runs_resumes_and_exports(tiny_data, tmp_path):
    cfg = TrainConfig(width=8, batch=4, epochs=0.5, eval_every=2, bf16="off", warmup_steps=2)
    run = tmp_path / "run"
    train(tiny_data, run, cfg, progress=False, max_minutes=0.0)  # stops after one step: a pause
    first = torch.load(run / "last.pt", weights_only=False)["step"]
    assert first == 1
    with pytest.raises(ValueError, match="--resume"):
        train(tiny_data, run, cfg, progress=False)
    final = train(tiny_data, run, cfg, resume=True, export=tmp_path / "export.pt", progress=False)
    ck = torch.load(run / "last.pt", weights_only=False)
    assert ck["step"] == 5  # ceil(0.5 * 39 / 4): the resumed run finished the planned steps
    model, meta = load_model(tmp_path / "export.pt")
    assert meta["steps"] == 5 and meta["history"][-1]["val_mse"] > 0
    assert final.exists()


def test_batch_images_augmentation_preserves_pairs(tiny_data):
    ds = dsmod.load(tiny_data)
    rng = np.random.default_rng(0)
    x, y = batch_images(ds, np.arange(4), 128, rng)
    assert x.shape == y.shape == (4, 1, 128, 128)
    # the augmented relay image is still the expert's answer for the augmented task image: λ2 is unchanged
    x0, y0 = batch_images(ds, np.arange(4), 128, None)
    np.testing.assert_allclose(x.sum((1, 2, 3)), x0.sum((1, 2, 3)), rtol=1e-3)


def test_long_chain_oversampling_draws_long_chains_by_the_factor(tiny_data):
    ds = dsmod.load(tiny_data)
    n_relay = ds.n_relay
    k = int(np.median(n_relay)) + 1
    rows = np.arange(len(ds))
    p = float((n_relay >= k).mean())
    assert 0 < p < 1
    assert row_sampler(ds, {128: rows}, TrainConfig()) is None  # uniform by default
    cdf = row_sampler(ds, {128: rows}, TrainConfig(long_chain_relays=k, long_chain_factor=3.0))[128]
    drawn = draw_rows(rows, cdf, 200_000, np.random.default_rng(0))
    share = float((n_relay[drawn] >= k).mean())
    assert share == pytest.approx(3 * p / (3 * p + 1 - p), abs=0.01)
    with pytest.raises(ValueError, match="long-chain-factor"):
        row_sampler(ds, {128: rows}, TrainConfig(long_chain_relays=k, long_chain_factor=-1.0))


@pytest.mark.slow
def test_torchrun_ddp_tiny(tiny_data, tmp_path):
    r = subprocess.run(["torchrun", "--nproc_per_node", "2", "-m", "controllers.training.train", "--data",
                        str(tiny_data), "--run", str(tmp_path / "ddp"), "--width", "8", "--batch", "2",
                        "--epochs", "0.2", "--bf16", "off"], cwd=ROOT, capture_output=True, text=True,
                       env={**os.environ, "PATH": str(Path(PY).parent) + os.pathsep + os.environ["PATH"]})
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "ddp" / "model.pt").exists()


def _tiny_planner(tmp_path, refine):
    save_model(tmp_path / "m.pt", ConvAE(ConvAEConfig(width=8)), {"train_config": {"image_size": 128}})
    return ConvAEPlanner.load(tmp_path / "m.pt", refine=refine)


def test_refine_connects_at_any_power(tmp_path):
    """Even an untrained net is connected with refine=True, at the requested power."""
    planner = _tiny_planner(tmp_path, refine=True)
    rng = np.random.default_rng(1)
    for power in (0.0, 21.0):
        ch = ChannelModel(power)
        for _ in range(3):
            task = rng.uniform(-2, 2, (4, 2)) * ch.cutoff_distance
            relay = planner.plan(task, power_dbm=power)
            assert connected(np.vstack([task, relay]), ch)


def test_planner_handles_wide_teams_and_bad_input(tmp_path):
    planner = _tiny_planner(tmp_path, refine=False)
    wide = np.array([[-150.0, 0.0], [150.0, 0.0]])  # wider than a 128-px (160 m) image
    plan = planner.plan_detailed(wide, 0.0)
    assert plan.input_image.shape == (256, 256)
    assert planner.plan(np.array([[5.0, 5.0]])).shape[1] == 2
    for bad in (np.zeros((0, 2)), np.array([[np.nan, 0.0]])):
        with pytest.raises(ValueError):
            planner.plan(bad)
    with pytest.raises(ValueError, match="range"):
        planner.plan(wide, power_dbm=99.0)


def test_expert_planner_caps_relays():
    task = np.array([[0.0, 0.0], [120.0, 0.0]])
    full = ExpertPlanner().plan_detailed(task, 0.0)
    capped = ExpertPlanner().plan_detailed(task, 0.0, max_relays=2)
    assert full.connected and len(full.relay_xy) == full.relays_needed == 4
    assert len(capped.relay_xy) == 2 and capped.relays_needed == 4 and not capped.connected
    assert len(allocate_relays(task, CH, 1)) == 1


def test_margin_choice_and_storage(tmp_path):
    from controllers.evaluation.margin import choose

    rows = [{"margin_db": 0.0, "connected": 0.90}, {"margin_db": 0.5, "connected": 0.962},
            {"margin_db": 0.75, "connected": 0.965}]
    assert choose(rows, 0.005)["margin_db"] == 0.5
    # a margin whose extra relays exceed the cap is not a candidate, however well it connects
    rows = [{**r, "relay_diff_mean": d} for r, d in zip(rows, (0.0, 0.4, 0.6))]
    assert choose(rows, 0.005, max_extra_relays=0.35)["margin_db"] == 0.0
    assert choose(rows, 0.005, max_extra_relays=0.5)["margin_db"] == 0.5
    assert choose(rows, 0.005, max_extra_relays=-1.0)["margin_db"] == 0.0  # none fits: no margin
    save_model(tmp_path / "m.pt", ConvAE(ConvAEConfig(width=8)), {"margin_db": 0.5})
    planner = ConvAEPlanner.load(tmp_path / "m.pt")
    assert planner.margin_db == 0.5
    assert ConvAEPlanner.load(tmp_path / "m.pt", margin_db=0.0).margin_db == 0.0
    # the margin enlarges the team in model space: the input image's blobs sit further apart
    team = np.array([[-30.0, 0.0], [30.0, 0.0]])
    a = ConvAEPlanner.load(tmp_path / "m.pt", margin_db=0.0).plan_detailed(team).input_image
    b = planner.plan_detailed(team).input_image
    col = lambda img: np.argmax(img[img.shape[0] // 2, : img.shape[1] // 2])
    assert col(b) < col(a)


def test_precision_options(tmp_path):
    torch.manual_seed(0)
    save_model(tmp_path / "m.pt", ConvAE(ConvAEConfig(width=8)), {})
    img = render(np.array([[0.0, 0.0], [20.0, 5.0]]), 128)[None]
    a = ConvAEPlanner.load(tmp_path / "m.pt", precision="fp32").infer(img)
    b = ConvAEPlanner.load(tmp_path / "m.pt", precision="bf16").infer(img)
    assert np.abs(a - b).max() < 0.1 * max(np.abs(a).max(), 1e-3)  # bf16 keeps ~3 digits per layer
    with pytest.raises(ValueError, match="precision"):
        ConvAEPlanner.load(tmp_path / "m.pt", precision="fp16")
    # the planner's bf16 weights, cast once, compute what autocast computes: bit for bit where the
    # CPU has bf16 units; where bf16 is emulated, channels-last and autocast's layout sum in a
    # different order, so they agree to a few bf16 roundings (8 bits of mantissa) of the output
    model, _ = load_model(tmp_path / "m.pt")
    x = torch.from_numpy(img)[:, None]
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        ref = model(x).float()[:, 0].clamp(0, 1).numpy()
    tol = 0.0 if cpu_has_bf16() else 2.0 ** -5 * float(np.abs(ref).max())
    assert np.abs(b - ref).max() <= tol


def test_planner_draws_teams_in_the_smallest_frame_training_used(tmp_path):
    """A run trained in per-team frames (size buckets from 128 px) is fed 128-px images for small teams."""
    team = np.array([[-20.0, 0.0], [20.0, 0.0]])
    for tc, size in (({"image_size": 256, "size_buckets": True}, 128), ({"image_size": 256}, 256),
                     ({"image_size": 128}, 128)):
        save_model(tmp_path / "m.pt", ConvAE(ConvAEConfig(width=8)), {"train_config": tc})
        plan = ConvAEPlanner.load(tmp_path / "m.pt").plan_detailed(team)
        assert plan.input_image.shape == (size, size), tc


def test_training_on_two_data_sets_reads_both(tiny_data, tmp_path):
    other = tmp_path / "other"
    dsmod.generate(other, dsmod.GenerateConfig(samples=20, shard_size=20, image_size=128, seed=12), workers=1,
                   progress=False)
    both = dsmod.load_many([tiny_data, other])
    a, b = dsmod.load(tiny_data), dsmod.load(other)
    assert len(both) == len(a) + len(b) and len(np.unique(both.index)) == len(both)
    np.testing.assert_array_equal(both.n_relay, np.concatenate([a.n_relay, b.n_relay]))
    cfg = TrainConfig(width=8, batch=4, epochs=0.2, eval_every=2, bf16="off", warmup_steps=2)
    _, meta = load_model(train([tiny_data, other], tmp_path / "run", cfg, progress=False))
    assert meta["samples_in_data"] == 60 and meta["data"] == f"{tiny_data},{other}"


def test_extraction_default_follows_refine_and_an_explicit_one_wins():
    planner = ConvAEPlanner.load()
    assert planner.extract.connect  # raw: the adaptive count
    planner.refine = True
    assert not planner.extract.connect  # refine repairs: the paper's peak count
    planner.extract = ExtractConfig(connect=True, grow=2)
    assert planner.extract.connect and planner.extract.grow == 2


def test_refine_ascent_repair_only_prunes_connected_proposals(tmp_path):
    from sim.radio import ChannelModel, algebraic_connectivity, connected

    ch = ChannelModel(0.0)
    task = np.array([[-25.0, 0.0], [25.0, 5.0], [0.0, 40.0]])
    # refine reads the peak count without the raw CNN's margin: the same proposal as this raw planner
    raw = ConvAEPlanner.load(margin_db=0.0, extract=ExtractConfig(connect=False)).plan(task)
    assert connected(np.vstack([task, raw]), ch)  # the shipped CNN connects this easy team by itself
    repair = ConvAEPlanner.load(refine=True, ascent="repair").plan(task)
    always = ConvAEPlanner.load(refine=True, ascent="always").plan(task)
    np.testing.assert_allclose(repair, raw)  # already pruned by the extraction: left as it came
    lam = lambda r: algebraic_connectivity(np.vstack([task, r]), ch)
    assert lam(always) > lam(repair)
    # a disconnected proposal (an untrained net's) is repaired: connected at the power asked
    tiny = _tiny_planner(tmp_path, refine=True)
    tiny.ascent = "repair"
    wide = np.array([[-90.0, 0.0], [90.0, 10.0], [0.0, 80.0]])
    assert connected(np.vstack([wide, tiny.plan(wide)]), ch)
    with pytest.raises(ValueError, match="ascent"):
        ConvAEPlanner.load(refine=True, ascent="sometimes")


def test_refine_plans_without_the_raw_cnns_margin(tmp_path):
    save_model(tmp_path / "m.pt", ConvAE(ConvAEConfig(width=8)), {"margin_db": 0.5, "train_config": {"image_size": 128}})
    planner = ConvAEPlanner.load(tmp_path / "m.pt")
    assert planner.margin_db == 0.5
    planner.refine = True  # read at plan time: the evaluation toggles one planner
    assert planner.margin_db == 0.0
    assert ConvAEPlanner.load(tmp_path / "m.pt", refine=True, margin_db=0.25).margin_db == 0.25


def test_shipped_fast_model_is_the_distilled_student_and_plans_the_paper_line():
    """The distilled model loads, is the narrow 4x4-kernel student, and places the paper's line
    relays (two task agents 69.8 m apart at 0 dBm need two relays near ±11 m)."""
    from controllers.planner import FAST_WEIGHTS

    planner = ConvAEPlanner.load(FAST_WEIGHTS, precision="fp32")
    assert planner.model.cfg.level_kernels == (4,) * 6 and planner.model.cfg.level_widths[0] < 64
    chain, meta = [], planner.meta  # its own stage, then each parent's record (a fine-tune keeps them)
    while isinstance(meta, dict):
        chain.append(meta)
        meta = meta.get("init_from")
    assert [m["distilled_from"]["file"] for m in chain if "distilled_from" in m][0] == "convae.pt"
    plan = planner.plan_detailed(np.array([[-34.91, 0.0], [34.91, 0.0]]))
    assert plan.connected and len(plan.relay_xy) == 2
    np.testing.assert_allclose(np.sort(np.abs(plan.relay_xy[:, 0])), [11.0, 11.0], atol=2.5)
