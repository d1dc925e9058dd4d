"""Relay planners behind one interface: the trained ConvAE (fast) and the expert (exact).

    from controllers.planner import ConvAEPlanner
    planner = ConvAEPlanner.load()                    # shipped weights; load(path) for others
    relay_xy = planner.plan(task_xy, power_dbm=0.0)   # (N, 2) -> (M, 2) metres
    planner = ConvAEPlanner.load(refine=True)         # connected at the requested power

Transmit power only rescales distance (d_c ∝ 10^(P / 10n)), so the model trained at
0 dBm serves any power: positions are scaled by d_c(0)/d_c(P) on the way in and back on
the way out. Teams wider than the training image get a larger image (the net is fully
convolutional) instead of failing.

The net runs in bf16 where the CPU has bf16 units, else in fp32 on ONNX Runtime where the
weights have an exported twin (`W.onnx` beside `W.pt`, `controllers.convae.onnx_runtime`),
else in PyTorch fp32: `ConvAEPlanner.load(precision=..., runtime=...)` picks one.
"""

from __future__ import annotations

import numbers
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import assets

if TYPE_CHECKING:  # torch loads only with the ConvAE: the expert planner does not pay for it
    from controllers.convae.model import ConvAE
    from controllers.convae.onnx_runtime import OnnxConvAE
from controllers.convae.extract import ExtractConfig, extract_relays, prune, team_connects
from controllers.convae.images import image_extent, render, size_for_extent
from controllers.convae.lloyd import precompile
from controllers.expert import FAST_METHOD, DisconnectedPlanWarning, ExpertConfig, Method, mst_seed, optimize
from controllers.limits import check_image_size, check_team_size
from sim.radio import CONNECTED_TOL, ChannelModel, algebraic_connectivity, check_positions, check_power, connected, spread_on_mst

DEFAULT_WEIGHTS = assets.path("models", "convae.pt")
# The distilled student (controllers.training.distill): a narrower net for CPUs without bf16 units;
# its speed and quality are in its card (assets/models/convae_fast.md). ConvAEPlanner.load(FAST_WEIGHTS).
FAST_WEIGHTS = assets.path("models", "convae_fast.pt")
REFERENCE = ChannelModel(0.0)  # the power the ConvAE was trained at


@dataclass
class Plan:
    """A planner's answer, with what a recorder may want to show."""

    relay_xy: np.ndarray  # (K, 2) metres, world frame
    relays_needed: int  # what the planner wanted before capping at max_relays
    input_image: np.ndarray | None = None  # (S, S) ConvAE input
    output_image: np.ndarray | None = None  # (S, S) ConvAE output
    lambda2: float = 0.0  # of [task; relay] at the requested power
    connected: bool = False  # a team of one is connected (it has no link to lose); λ2 is 0 there
    image_extent: tuple[float, float, float, float] | None = None  # (xmin, xmax, ymin, ymax) m the images cover


def _team_frame(task_xy: np.ndarray, channel: ChannelModel) -> tuple[np.ndarray, float]:
    """(centre (2,), scale s): model-space positions are (x - centre) * s at 0 dBm."""
    centre = 0.5 * (task_xy.min(axis=0) + task_xy.max(axis=0))
    return centre, channel.distance_scale(REFERENCE)


def check_max_relays(max_relays: object) -> int | None:
    """Validate a relay cap: None (no cap) or a whole number >= 0, else a one-line ValueError."""
    if max_relays is None:
        return None
    if isinstance(max_relays, (bool, np.bool_)) or not isinstance(max_relays, numbers.Integral) or max_relays < 0:
        raise ValueError(f"max_relays must be None or a whole number >= 0, got {max_relays!r}")
    return int(max_relays)


def _check_team(task_xy: np.ndarray) -> np.ndarray:
    task_xy = check_positions(task_xy, "task_xy")
    if len(task_xy) == 0:
        raise ValueError("task_xy is empty: a plan needs at least one task agent")
    return task_xy


def allocate_relays(task_xy: np.ndarray, channel: ChannelModel, budget: int) -> np.ndarray:
    """At most `budget` relays on the task team's MST edges, `(K, 2)`.

    Each relay goes to the edge whose hops are currently longest (so a short budget still
    shortens the worst gaps first); an edge with k relays has k + 1 equal hops.
    """
    full = mst_seed(task_xy, channel)
    if len(full) <= budget or len(task_xy) < 2:
        return full
    return spread_on_mst(task_xy, budget)  # coincident agents stay edges of length 0


def fill_gaps(task_xy: np.ndarray, relay_xy: np.ndarray, channel: ChannelModel) -> np.ndarray:
    """Add relays on every remaining MST gap of the whole team longer than the comm range."""
    extra = mst_seed(np.vstack([task_xy, relay_xy]), channel)
    return np.vstack([relay_xy, extra])


class ExpertPlanner:
    """The optimization expert as a planner (MST seed, then Eq. 4 iterated)."""

    def __init__(self, method: Method = FAST_METHOD, config: ExpertConfig | None = None) -> None:
        self.method, self.config = method, config or ExpertConfig()

    def plan(self, task_xy: np.ndarray, power_dbm: float = 0.0) -> np.ndarray:
        return self.plan_detailed(task_xy, power_dbm).relay_xy

    def plan_detailed(self, task_xy: np.ndarray, power_dbm: float = 0.0, max_relays: int | None = None) -> Plan:
        task_xy = _check_team(task_xy)
        max_relays = check_max_relays(max_relays)
        channel = ChannelModel(check_power(power_dbm))
        check_team_size(task_xy, channel)
        needed = len(mst_seed(task_xy, channel))
        seed = allocate_relays(task_xy, channel, needed if max_relays is None else max_relays)
        team = np.vstack([task_xy, seed])
        if len(team) >= 2 and algebraic_connectivity(team, channel) > 1e-9:
            relays = optimize(task_xy, seed, channel, self.config, self.method).relay_xy
        else:  # too few relays to connect: the even split is the best a local method can do
            relays = seed
        plan = _finish(task_xy, relays, needed, channel)
        _warn_if_disconnected(plan, max_relays, channel)
        return plan


def _warn_if_disconnected(plan: Plan, max_relays: int | None, channel: ChannelModel) -> None:
    """Say so when an uncapped plan does not connect its team (a capped one may not be able to)."""
    if not plan.connected and (max_relays is None or plan.relays_needed <= max_relays):
        warnings.warn(f"the plan ({len(plan.relay_xy)} relays) leaves the team disconnected at "
                      f"{channel.power_dbm:g} dBm (λ2 = {plan.lambda2:.1e}); Plan.connected is False",
                      DisconnectedPlanWarning, stacklevel=3)


def _finish(task_xy: np.ndarray, relay_xy: np.ndarray, needed: int, channel: ChannelModel,
            images: tuple[np.ndarray, np.ndarray, tuple[float, float, float, float]] | None = None) -> Plan:
    team = np.vstack([task_xy, relay_xy])
    lam = algebraic_connectivity(team, channel) if len(team) >= 2 else 0.0
    inp, out, extent = images if images is not None else (None, None, None)
    return Plan(relay_xy, needed, inp, out, lam, len(team) < 2 or lam > CONNECTED_TOL, extent)  # = connected()


def _bf16_copy(model: "ConvAE") -> "ConvAE":
    """The net with bf16, channels-last weights, for inference.

    Autocast computes the same thing (the outputs agree bit for bit) but casts every weight
    again on each call, because its cast cache lives only as long as one autocast block.
    """
    import copy

    import torch

    net = copy.deepcopy(model).to(dtype=torch.bfloat16, memory_format=torch.channels_last)
    return net.requires_grad_(False).eval()


PRECISIONS = ("auto", "fp32", "bf16")
RUNTIMES = ("auto", "torch", "onnx")


def runs_bf16(precision: str, runtime: str = "auto") -> bool:
    """Whether a planner with these settings runs the net in bf16: asked for, or "auto" on a CPU
    with bf16 units (AMX / AVX512-BF16) unless ONNX Runtime (fp32 only) is asked for."""
    from controllers.convae.model import cpu_has_bf16

    return precision == "bf16" or (precision == "auto" and runtime != "onnx" and cpu_has_bf16())


def _open_twin(model: "ConvAE", onnx_path: Path | str | None, required: bool) -> "OnnxConvAE | None":
    """The weights' ONNX twin on ONNX Runtime, or None (no onnxruntime, no twin, or a stale one:
    PyTorch fp32 then runs the same net). With `required`, each of those is a one-line error."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        if required:
            raise ValueError("runtime 'onnx' needs the onnxruntime package: pip install onnxruntime") from None
        return None
    from controllers.convae.onnx_runtime import OnnxConvAE, weights_sha256

    if onnx_path is None or not Path(onnx_path).is_file():
        if required:
            raise ValueError(f"runtime 'onnx' needs the weights' ONNX twin, {onnx_path or 'WEIGHTS.onnx'}: write it "
                             f"with `python -m controllers.convae.onnx_runtime WEIGHTS.pt`")
        return None
    import torch

    try:
        return OnnxConvAE(Path(onnx_path), weights_sha256(model), threads=torch.get_num_threads())
    except ValueError as exc:
        if required:
            raise
        warnings.warn(f"{exc}; running PyTorch fp32 meanwhile", StaleTwinWarning, stacklevel=3)
        return None


class StaleTwinWarning(UserWarning):
    """The ONNX file beside a model's weights does not match them (PyTorch runs instead)."""


def min_image_size(meta: dict) -> int:
    """Smallest image the planner renders a team in, for weights with training metadata `meta`.

    The net is fully convolutional but not size-invariant: its six stride-2 layers and zero
    padding make the output depend on where in the frame, and in how large a frame, a team
    sits, and rendering a small team in a larger image than training used breaks it. So a
    team is drawn in the smallest image that holds it, and never smaller than the smallest
    training size: the training size, or 128 px for runs trained in per-team frames
    (`size_buckets`).
    """
    tc = meta.get("train_config", {})
    return 128 if tc.get("size_buckets") else int(tc.get("image_size", 128))


class ConvAEPlanner:
    """The ConvAE pipeline: render, infer, extract (paper §III), optionally refine."""

    def __init__(self, model: "ConvAE", meta: dict | None = None, refine: bool = False,
                 extract: ExtractConfig | None = None, refine_iters: int = 30,
                 margin_db: float | None = None, precision: str = "auto", ascent: str = "always",
                 runtime: str = "auto", onnx_path: Path | str | None = None) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got {precision!r}")
        if ascent not in ("always", "repair"):
            raise ValueError(f"ascent must be 'always' or 'repair', got {ascent!r}")
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {', '.join(map(repr, RUNTIMES))}, got {runtime!r}")
        if runtime == "onnx" and precision == "bf16":
            raise ValueError("runtime 'onnx' runs fp32 only; use precision 'fp32' or 'auto', or runtime 'torch'")
        # bf16 with channels_last is the fast path where the CPU has bf16 units (AMX / AVX512-BF16)
        self.bf16 = runs_bf16(precision, runtime)
        self.model = model.eval()
        self._net = _bf16_copy(model) if self.bf16 else self.model
        # fp32: the exported twin on ONNX Runtime where there is one (controllers.convae.onnx_runtime)
        self._onnx = None if self.bf16 or runtime == "torch" else _open_twin(model, onnx_path, required=runtime == "onnx")
        self.meta = meta or {}
        self.refine = refine
        # With refine: "always" climbs λ2 from every proposal; "repair" only from proposals that
        # needed relays added (a connected CNN proposal is only pruned), for planning at 2 Hz.
        self.ascent = ascent
        self._margin_db = None if margin_db is None else float(margin_db)
        self._extract = extract
        self.refine_config = ExpertConfig(max_iters=refine_iters, polish_iters=refine_iters // 2)
        self.min_size = min_image_size(self.meta)
        precompile()  # numba's compiled Lloyd loads here, with the weights, not in the first plan()

    @property
    def runtime(self) -> str:
        """What runs the net: "onnx" (ONNX Runtime, fp32), "torch-fp32" or "torch-bf16"."""
        return "onnx" if self._onnx is not None else ("torch-bf16" if self.bf16 else "torch-fp32")

    @property
    def margin_db(self) -> float:
        """Plan as if the radio were this many dB weaker (the team is drawn larger, so relays land
        closer together than the range needs and sub-metre placement errors still connect).

        Default: the margin stored with the weights (chosen on a validation set) for the raw CNN,
        0 with `refine`, whose repair step supplies connectivity. Read at plan time, so toggling
        `refine` on a planner switches the default with it.
        """
        if self._margin_db is not None:
            return self._margin_db
        return 0.0 if self.refine else float(self.meta.get("margin_db", 0.0))

    @property
    def extract(self) -> ExtractConfig:
        """How relays are read off the output image (`controllers.convae.extract`).

        Default: the adaptive count (admit dimmer peaks and more Lloyd centres until the team
        connects) for the raw CNN; the paper's peak count with `refine`, whose repair supplies
        connectivity (the adaptive count's lean, just-connected proposals leave the refinement
        less slack). Read at plan time, like `margin_db`.
        """
        return self._extract if self._extract is not None else ExtractConfig(connect=not self.refine)

    @extract.setter
    def extract(self, cfg: ExtractConfig | None) -> None:
        self._extract = cfg

    @classmethod
    def load(cls, path: Path | str | None = None, refine: bool = False, **kwargs) -> "ConvAEPlanner":
        """Load weights (default: the shipped `assets/models/convae.pt`)."""
        from controllers.convae.model import load_model  # torch: loaded by the ConvAE alone

        from controllers.convae.onnx_runtime import onnx_path_for

        path = Path(path) if path is not None else DEFAULT_WEIGHTS
        model, meta = load_model(path)
        kwargs.setdefault("onnx_path", onnx_path_for(path))
        return cls(model, meta, refine=refine, **kwargs)

    def infer(self, images: np.ndarray) -> np.ndarray:
        """Batch of task images `(B, S, S)` -> relay images `(B, S, S)`."""
        import torch  # loaded once: this planner's weights already needed it

        if self._onnx is not None:
            return self._onnx(images)
        x = torch.from_numpy(np.ascontiguousarray(images, np.float32))[:, None]
        with torch.inference_mode():
            if not self.bf16:
                return self._net(x)[:, 0].clamp_(0.0, 1.0).numpy()
            y = self._net(x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last))
            return y[:, 0].float().clamp_(0.0, 1.0).numpy()

    def plan(self, task_xy: np.ndarray, power_dbm: float = 0.0) -> np.ndarray:
        return self.plan_detailed(task_xy, power_dbm).relay_xy

    def plan_detailed(self, task_xy: np.ndarray, power_dbm: float = 0.0, max_relays: int | None = None) -> Plan:
        task_xy = _check_team(task_xy)
        max_relays = check_max_relays(max_relays)
        channel = ChannelModel(check_power(power_dbm))
        check_team_size(task_xy, channel)
        centre, s = _team_frame(task_xy, channel)
        s *= 10.0 ** (self.margin_db / (10.0 * REFERENCE.decay))
        q = (task_xy - centre) * s  # model space: 0 dBm (less the margin), centred
        size = size_for_extent(float(np.abs(q).max()), minimum=self.min_size)
        check_image_size(size, channel.power_dbm)
        inp = render(q, size)
        out = self.infer(inp[None])[0]
        relays = extract_relays(out, q, REFERENCE, self.extract)
        if self.refine:
            refined = self._refine(q, relays, max_relays)
            if not team_connects(q, refined, REFERENCE) and self.extract.connect is False:
                # the refinement starts from the peak count; where its repair falls short, the
                # adaptive count's plan (the raw CNN's) may still connect: never return worse
                adaptive = extract_relays(out, q, REFERENCE, ExtractConfig(connect=True))
                if team_connects(q, adaptive, REFERENCE):
                    refined = adaptive
            relays = refined
        needed = len(relays)  # before capping at max_relays
        if max_relays is not None and len(relays) > max_relays:
            relays = relays[:max_relays]  # brightest peaks first
        plan = _finish(task_xy, relays / s + centre, needed, channel, (inp, out, image_extent(centre, size, s)))
        _warn_if_disconnected(plan, max_relays, channel)
        return plan

    def _refine(self, q: np.ndarray, relays: np.ndarray, max_relays: int | None) -> np.ndarray:
        """A few expert steps from the CNN's proposal (model space, 0 dBm).

        A disconnected proposal first gets relays on its remaining long gaps (so it is
        connected by construction); relays the team does not need are pruned, then the
        survivors climb λ2 (an ascent from a connected start stays connected). With
        `ascent="repair"` a proposal that was connected as it came is only pruned.

        Pruning comes before the ascent, not after it (then ascending again): one ascent instead
        of two, for the same relays.
        """
        if len(q) + len(relays) < 2:
            return relays
        repaired = not connected(np.vstack([q, relays]), REFERENCE)
        if repaired:
            relays = fill_gaps(q, relays, REFERENCE)
        if len(relays) == 0 or (max_relays is not None and len(relays) > max_relays):
            return relays
        if algebraic_connectivity(np.vstack([q, relays]), REFERENCE) < 1e-9:
            return relays
        if repaired or not self.extract.prune:  # the extraction already pruned a connected proposal
            relays = prune(q, relays, REFERENCE)
        if not len(relays) or (self.ascent == "repair" and not repaired):
            return relays
        return optimize(q, relays, REFERENCE, self.refine_config, "gradient").relay_xy


__all__ = ["ConvAEPlanner", "ExpertPlanner", "Plan", "DisconnectedPlanWarning", "StaleTwinWarning", "PRECISIONS", "RUNTIMES", "runs_bf16", "FAST_WEIGHTS", "allocate_relays", "fill_gaps", "DEFAULT_WEIGHTS"]
