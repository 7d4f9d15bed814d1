"""onnxruntime sessions of the two graphs, their metadata, and the checks that they belong together.

One :class:`OnnxModel` holds both sessions and can serve any number of :class:`~matrack_rt.Tracker`
instances (sessions are read-only; ``InferenceSession.run`` is thread-safe).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from .config import MATrackConfig
from .errors import ConfigError, ModelFileError, ModelMismatchError
from .graph_io import (
    FORMAT_VERSION, GRAPH1_INPUTS, GRAPH1_OUTPUTS, GRAPH2_INPUTS, GRAPH2_OUTPUTS, INPUT_FORMAT,
    ROLE_BACKBONE, ROLE_NTC, find_ntc_path, ntc_path_for,
)

# Runtime settings a graph's metadata may recommend (key matrack_rt.<name>) and Tracker takes: the upper bound of
# each (the lower is 0) and what it means. A lead beyond 2 frames of velocity is a guess, not a lead.
RUNTIME_SETTINGS = {
    "window_power": (math.inf, "the Hanning window's power; 1: OSTrack's window, 0: none"),
    "motion_lead": (2.0, "frames of velocity the search region leads a tracked box by; 0: none"),
    "scale_penalty": (1.0, "SiamRPN's size-change penalty k ranking the peak; 0: none"),
    "size_lr": (1.0, "SiamRPN's size smoothing rate (times the penalty and score at the peak); 0: none, the peak's size"),
}


def check_runtime_setting(name: str, value) -> float:
    """``value`` of the runtime setting ``name`` (RUNTIME_SETTINGS) as a float, or ConfigError saying what is expected."""
    high, meaning = RUNTIME_SETTINGS[name]
    if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
            or not 0 <= value <= high):
        bound = ">= 0" if high == math.inf else f"in [0, {high:g}]"
        raise ConfigError(f"{name} must be a finite number {bound} ({meaning}), got {value!r}")
    return float(value)


_SKIP_PROVIDERS = {"AzureExecutionProvider"}  # remote inference, never a local default


@dataclass(frozen=True)
class LostSearch:
    """How the tracker looks for a lost target (``ok`` False): after ``delay`` lost frames the search
    region grows by ``growth`` per frame, up to ``max_scale`` times its side (DaSiamRPN's
    local-to-global search). A peak found in a widened region is taken only if its score exceeds
    ``reacquire`` as well as the lost threshold (ours: a wide region holds more look-alikes, and on
    real footage a target that only dipped for a frame or two is still near its last box, so a weak
    far-away peak is more often a look-alike than the target; 0 = the lost threshold alone). After
    ``scan`` lost frames (0 = never) the widest region steps across the whole frame instead, one
    region per frame (:func:`~matrack_rt.geometry.scan_centres`), so a target that left the frame
    and came back elsewhere is found again (ours: DaSiamRPN's global search spread over frames). With
    ``coast`` > 0 the region of a lost target moves on along the box's last velocity, up to ``coast``
    frames' worth (:func:`~matrack_rt.geometry.coasted_box`; ours: a target that passes behind an
    occluder comes out further along its path, often at the edge of a region left where it vanished,
    where the Hanning window is near 0). The reported box stays where it was. The default searches only
    where the target was last seen."""

    growth: float = 1.0
    max_scale: float = 1.0
    delay: int = 0
    reacquire: float = 0.0
    scan: int = 0
    coast: int = 0

    KEYS = ("lost_search_growth", "lost_search_max_scale", "lost_search_delay")
    # optional keys: files exported before them have none (= 0)
    REACQUIRE_KEY, SCAN_KEY, COAST_KEY = "lost_search_reacquire", "lost_search_scan", "lost_search_coast"

    def __post_init__(self) -> None:
        for name in ("growth", "max_scale"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 1:
                raise ConfigError(f"LostSearch.{name} must be a finite number >= 1, got {v!r}")
        if isinstance(self.delay, bool) or not isinstance(self.delay, int) or self.delay < 0:
            raise ConfigError(f"LostSearch.delay must be an int >= 0, got {self.delay!r}")
        r = self.reacquire
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.0 <= r < 1.0:
            raise ConfigError(f"LostSearch.reacquire must be a score in [0, 1), got {r!r}")
        if isinstance(self.scan, bool) or not isinstance(self.scan, int) or self.scan < 0:
            raise ConfigError(f"LostSearch.scan must be an int >= 0 (lost frames before the frame is scanned; "
                              f"0 = never), got {self.scan!r}")
        if isinstance(self.coast, bool) or not isinstance(self.coast, int) or self.coast < 0:
            raise ConfigError(f"LostSearch.coast must be an int >= 0 (frames the region of a lost target moves on "
                              f"along its last velocity; 0 = it stays), got {self.coast!r}")

    @classmethod
    def parse(cls, text: str, sep: str = ",") -> LostSearch:
        """``"GROWTH<sep>MAX_SCALE<sep>DELAY[<sep>REACQUIRE[<sep>SCAN[<sep>COAST]]]"`` (command lines:
        ``1.5,3,3``, ``1.5,3,3,0.3``, ``1.5,3,3,0.3,20`` or ``1.5,3,3,0.3,0,5``; in a list, ``1.5:3:3``)."""
        try:
            parts = text.split(sep)
            if len(parts) not in (3, 4, 5, 6):
                raise ValueError(text)
            values = (float(parts[0]), float(parts[1]), int(parts[2]), *(float(v) for v in parts[3:4]),
                      *(int(v) for v in parts[4:]))
        except ValueError as exc:
            raise ConfigError(f"expected GROWTH{sep}MAX_SCALE{sep}DELAY[{sep}REACQUIRE[{sep}SCAN[{sep}COAST]]] "
                              f"(e.g. 1.5{sep}3{sep}3), got {text!r}") from exc
        return cls(*values)  # range checks in __post_init__

    def spec(self, sep: str = ":") -> str:
        """The text :meth:`parse` reads back (the optional fields only when they are set)."""
        parts = [f"{self.growth:g}", f"{self.max_scale:g}", str(self.delay)]
        if self.reacquire or self.scan or self.coast:
            parts.append(f"{self.reacquire:g}")
        if self.scan or self.coast:
            parts.append(str(self.scan))
        if self.coast:
            parts.append(str(self.coast))
        return sep.join(parts)

    def to_props(self) -> dict[str, str]:
        props = {f"matrack_rt.{k}": repr(v) for k, v in zip(self.KEYS, (self.growth, self.max_scale, self.delay))}
        return props | {f"matrack_rt.{self.REACQUIRE_KEY}": repr(float(self.reacquire)),
                        f"matrack_rt.{self.SCAN_KEY}": repr(int(self.scan)),
                        f"matrack_rt.{self.COAST_KEY}": repr(int(self.coast))}

    @classmethod
    def from_props(cls, props: dict[str, str]) -> LostSearch | None:
        """The graphs' recommendation, or None when they have none (files exported before it)."""
        keys = [f"matrack_rt.{k}" for k in cls.KEYS]
        present = [k in props for k in keys]
        if not any(present):
            return None
        if not all(present):
            raise ValueError(f"{keys[present.index(False)]} is missing beside {keys[present.index(True)]}")
        try:
            return cls(float(props[keys[0]]), float(props[keys[1]]), int(props[keys[2]]),
                       float(props.get(f"matrack_rt.{cls.REACQUIRE_KEY}", "0")),
                       int(props.get(f"matrack_rt.{cls.SCAN_KEY}", "0")),
                       int(props.get(f"matrack_rt.{cls.COAST_KEY}", "0")))
        except ConfigError as exc:
            raise ValueError(str(exc)) from exc


@dataclass(frozen=True)
class ModelMetadata:
    """What the runtime reads from a graph's ``metadata_props``."""

    role: str
    model_id: str
    config_name: str
    search_size: int
    template_size: int
    search_factor: float
    template_factor: float
    output_stride: int
    feat_size: int
    update_low: float
    update_high: float
    precision: str
    exporter_version: str
    lost_threshold: float | None
    props: dict
    search_min_side: int = 0  # optional key: files exported before it was added crop without a floor
    template_min_side: int = 0  # optional key, as search_min_side
    lost_search: LostSearch | None = None  # optional: how a lost target is searched for
    window_power: float = 1.0  # optional key: the Hanning window's power (files exported before it: OSTrack's, 1)
    motion_lead: float = 0.0  # optional key: how far the search region leads the box along its velocity (0: none)
    scale_penalty: float = 0.0  # optional key: SiamRPN's size-change penalty (0: none)
    size_lr: float = 0.0  # optional key: SiamRPN's size smoothing rate (0: none)
    batch: str = "1"  # optional key: "dynamic" when every input and output has a symbolic batch axis (MultiTracker)

    @classmethod
    def from_props(cls, props: dict[str, str], source: str) -> ModelMetadata:
        def get(key: str) -> str:
            full = f"matrack_rt.{key}"
            if full not in props:
                raise ModelFileError(
                    f"{source} is not a matrack-rt graph: metadata key {full!r} is missing "
                    "(export it with export/export_onnx.py)"
                )
            return props[full]

        if get("format") != FORMAT_VERSION:
            raise ModelFileError(f"{source}: graph format {get('format')!r}, this runtime reads {FORMAT_VERSION!r} "
                                 "(re-export the checkpoint with export/export_onnx.py)")
        if get("input_format") != INPUT_FORMAT:
            raise ModelFileError(f"{source}: input format {get('input_format')!r}, expected {INPUT_FORMAT!r}")
        try:
            lost = props.get("matrack_rt.lost_threshold")
            meta = cls(
                role=get("role"), model_id=get("model_id"), config_name=get("config_name"),
                search_size=int(get("search_size")), template_size=int(get("template_size")),
                search_factor=float(get("search_factor")), template_factor=float(get("template_factor")),
                output_stride=int(get("output_stride")), feat_size=int(get("feat_size")),
                update_low=float(get("update_low")), update_high=float(get("update_high")),
                precision=get("precision"), exporter_version=get("exporter_version"),
                lost_threshold=float(lost) if lost is not None else None, props=dict(props),
                search_min_side=int(props.get("matrack_rt.search_min_side", "0")),
                template_min_side=int(props.get("matrack_rt.template_min_side", "0")),
                lost_search=LostSearch.from_props(props),
                window_power=float(props.get("matrack_rt.window_power", "1.0")),
                motion_lead=float(props.get("matrack_rt.motion_lead", "0.0")),
                scale_penalty=float(props.get("matrack_rt.scale_penalty", "0.0")),
                size_lr=float(props.get("matrack_rt.size_lr", "0.0")),
                batch=props.get("matrack_rt.batch", "1"),
            )
        except ValueError as exc:
            raise ModelFileError(f"{source}: malformed matrack-rt metadata: {exc}") from exc
        for key in ("search_min_side", "template_min_side"):
            if getattr(meta, key) < 0:
                raise ModelFileError(f"{source}: {key} {getattr(meta, key)} < 0 in metadata")
        for key in RUNTIME_SETTINGS:
            try:
                check_runtime_setting(key, getattr(meta, key))
            except ConfigError as exc:
                raise ModelFileError(f"{source}: metadata {exc}") from exc
        if meta.batch not in ("1", "dynamic"):
            raise ModelFileError(f"{source}: metadata batch {meta.batch!r}, expected '1' or 'dynamic'")
        if meta.feat_size * meta.output_stride != meta.search_size:
            raise ModelFileError(f"{source}: feat_size x output_stride != search_size in metadata")
        return meta

    @property
    def config(self) -> dict:
        return json.loads(self.props.get("matrack_rt.config", "{}"))

    @property
    def token_shapes(self) -> dict[str, tuple[int, int, int]]:
        """Shapes of the float inputs: ``template_tokens`` (graph 1), ``search_tokens`` and
        ``dynamic_tokens`` (graph 2), from the configuration in the metadata."""
        try:
            cfg = MATrackConfig.from_dict(self.config)
        except ConfigError as exc:
            raise ModelFileError(f"{self.config_name}: the configuration in its metadata is unusable: {exc}") from exc
        lay, c = cfg.layout, cfg.embed_dim
        return {"template_tokens": (1, cfg.template_token_rows, c),
                "search_tokens": (1, lay.search, c), "dynamic_tokens": (1, lay.template, c)}

    def zero_tokens(self) -> tuple[np.ndarray, np.ndarray]:
        """Placeholder (search_tokens, dynamic_tokens) for graph 2 at init, when only its
        ``template_tokens`` output is wanted."""
        shapes = self.token_shapes
        return (np.zeros(shapes["search_tokens"], np.float32), np.zeros(shapes["dynamic_tokens"], np.float32))


def default_providers() -> list[str]:
    """Every provider this onnxruntime build offers, in its priority order (CPU last)."""
    provs = [p for p in ort.get_available_providers() if p not in _SKIP_PROVIDERS]
    if "CPUExecutionProvider" in provs:
        provs.remove("CPUExecutionProvider")
    return provs + ["CPUExecutionProvider"]


def cpuinfo_field(name: str, cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> str | None:
    """The first CPU's ``name`` line of /proc/cpuinfo (``"flags"``, ``"model name"``), or None where it cannot be
    read (other systems, other architectures' field names)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == name:
            return value.strip()
    return None


def usable_physical_cores(sysfs: str | os.PathLike = "/sys/devices/system/cpu") -> int:
    """Physical cores this process may run on (Linux: its CPU affinity mask, hyperthreads of one core
    counted once, from sysfs topology); 0 where that cannot be read (other systems), meaning "let
    onnxruntime count"."""
    if not hasattr(os, "sched_getaffinity"):
        return 0
    cores = set()
    for cpu in sorted(os.sched_getaffinity(0)):
        topo = Path(sysfs) / f"cpu{cpu}" / "topology"
        try:
            cores.add(((topo / "physical_package_id").read_text().strip(), (topo / "core_id").read_text().strip()))
        except OSError:
            return 0
    return len(cores)


def default_intra_op_threads(props: dict[str, str], sysfs: str | os.PathLike = "/sys/devices/system/cpu") -> int:
    """Threads for graph 1 when the caller did not choose and no calibration exists: the model's own
    recommendation (``matrack_rt.intra_op_threads`` in its metadata), else the usable physical cores
    (:func:`usable_physical_cores`), else 0 (onnxruntime's own count).

    Measured with benchmarks/fps.py on the 2-core development machines, the edge tracker was
    faster on 1 thread on one day's Intel Xeon and on 2 threads on another day's AMD EPYC (fp32, 2 vs
    1 threads: 195 vs 134 FPS, later 280 vs 183): no rule holds across machines, so the default is all
    cores and ``matrack-rt calibrate`` measures the machine at hand. The count is given explicitly
    rather than left at onnxruntime's 0: 0 uses the same number of threads but pins them to cores
    (an explicit count does not), and on a shared host a pinned thread cannot leave a busy core. Speed
    does not decide it: in fps.py with settled, reshuffled turns (int8, by whole run) pinned 0 read
    0.86x explicit 2 for one model and 1.03x for the other.
    """
    if "matrack_rt.intra_op_threads" in props:
        try:
            return max(int(props["matrack_rt.intra_op_threads"]), 0)
        except ValueError:
            pass
    return usable_physical_cores(sysfs)


# onnxruntime graph rewrites the runtime turns off, each measured slower than what it replaces.
# SkipLayerNormFusion merges a residual Add and the LayerNorm after it into one SkipLayerNormalization
# node; on graph 1 that node took 105 us against ~35 us for the Add and LayerNorm it replaced (per-node
# profile, 1 thread, AVX2 AMD EPYC). Graph 1 as a whole gains within noise (ort_modes.py:
# 1.006x at 1 thread, 1.002x at 2; outputs equal within 1.5e-6); `fps.py --ablations` times both ways.
# CPU sessions only: on a GPU provider the fused kernel is the fast one.
CPU_DISABLED_OPTIMIZERS = ("SkipLayerNormFusion",)


def disabled_optimizers_for(providers: list[str]) -> tuple[str, ...]:
    """The rewrites to turn off for a session on ``providers``: ``CPU_DISABLED_OPTIMIZERS`` when the CPU
    runs the graph (it is the only provider), none when a GPU or other accelerator provider comes first."""
    return CPU_DISABLED_OPTIMIZERS if list(providers) == ["CPUExecutionProvider"] else ()


def _session(path: Path, providers: list[str], threads: int, spin: bool = True) -> ort.InferenceSession:
    if not path.is_file():
        raise ModelFileError(f"model file not found: {path}")
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads:
        opts.intra_op_num_threads = threads
    if not spin:  # idle pool threads sleep instead of spinning (frees cores for the rest of the loop)
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), opts, providers=providers,
                                    disabled_optimizers=list(disabled_optimizers_for(providers)))
    except Exception as exc:  # onnxruntime raises its own (non-OSError) types for bad files
        raise ModelFileError(f"cannot load {path} as an ONNX model: {exc}") from exc


def _check_io(sess: ort.InferenceSession, path: Path, inputs, outputs, shapes: dict, batch: str = "1") -> None:
    """The session's inputs and outputs are the contract's; each input's shape is the metadata's, its batch axis
    1 or, for ``batch = "dynamic"``, symbolic."""
    got_in = [i.name for i in sess.get_inputs()]
    got_out = [o.name for o in sess.get_outputs()]
    if got_in != list(inputs):
        raise ModelMismatchError(f"{path}: inputs {got_in}, expected {list(inputs)}")
    if not set(outputs) <= set(got_out):
        raise ModelMismatchError(f"{path}: outputs {got_out}, expected {list(outputs)}")
    for i in sess.get_inputs():
        want = list(shapes[i.name][0]) if i.name in shapes else None
        if want is not None and batch == "dynamic":
            want[0] = i.shape[0] if isinstance(i.shape[0], str) else "a symbolic batch axis"
        if want is not None and list(i.shape) != want:
            raise ModelMismatchError(
                f"{path}: input {i.name!r} has shape {i.shape}, but its metadata implies {want}"
            )
        if i.name in shapes and i.type != shapes[i.name][1]:
            raise ModelMismatchError(f"{path}: input {i.name!r} is {i.type}, expected {shapes[i.name][1]}")


class OnnxModel:
    """Both graphs of an exported model, loaded once.

    Args:
        path: graph 1 (backbone + head). Graph 2 is ``ntc_path`` or, by default, the file beside it
            named ``<name>.ntc.onnx`` for ``<name>.onnx`` (for a variant ``<name>.int8.onnx`` without
            its own, the fp32 graph's ``<name>.ntc.onnx``: :func:`~matrack_rt.graph_io.find_ntc_path`).
        providers: onnxruntime execution providers; default :func:`default_providers`.
        intra_op_threads: graph-1 threads; ``None`` (default) = :func:`default_intra_op_threads` (the
            model's recommendation, else the usable physical cores); 0 = all cores. Graph 2 (NTC +
            template encoding, every 10th frame at most) runs on one thread. This machine's
            calibration (``matrack-rt calibrate``) is applied by :func:`matrack_rt.loader.load_model`
            and ``Tracker``, which pass its choice here.
        spin: let idle intra-op threads spin (``None`` or True, onnxruntime's default) or sleep.
    """

    def __init__(self, path: str | os.PathLike, ntc_path: str | os.PathLike | None = None, *,
                 providers: list[str] | None = None, intra_op_threads: int | None = None,
                 spin: bool | None = None) -> None:
        if intra_op_threads is not None and (not isinstance(intra_op_threads, int) or intra_op_threads < 0):
            raise ModelMismatchError(f"intra_op_threads must be None or an int >= 0, got {intra_op_threads!r}")
        if spin is not None and not isinstance(spin, bool):
            raise ModelMismatchError(f"spin must be None, True or False, got {spin!r}")
        if not isinstance(path, (str, os.PathLike)):
            raise ModelFileError(f"model must be a path to an .onnx file, got {type(path).__name__}")
        self.path = Path(path)
        self.ntc_path = Path(ntc_path) if ntc_path is not None else find_ntc_path(self.path)
        self.providers = list(providers) if providers is not None else default_providers()
        unknown = [p for p in self.providers if p not in ort.get_available_providers()]
        if unknown:
            raise ModelMismatchError(f"providers {unknown} not available; this onnxruntime offers {ort.get_available_providers()}")
        self._g1 = _session(self.path, self.providers, intra_op_threads or 0, spin is not False)
        self.calibrated = False  # set by matrack_rt.loader when this machine's calibration chose the threads
        if intra_op_threads is None:
            intra_op_threads = default_intra_op_threads(self._g1.get_modelmeta().custom_metadata_map)
            if intra_op_threads:  # rebuild with the choice (metadata needs a session to read)
                self._g1 = _session(self.path, self.providers, intra_op_threads, spin is not False)
        spin = spin is not False
        self.spin = spin
        self.intra_op_threads = intra_op_threads
        if not self.ntc_path.is_file():
            raise ModelFileError(
                f"NTC graph not found: {self.ntc_path} (expected beside {self.path.name} as "
                f"{Path(ntc_path_for(self.path.name)).name}, or pass ntc_path=)"
            )
        self._g2 = _session(self.ntc_path, self.providers, 1, spin)
        self.metadata = ModelMetadata.from_props(self._g1.get_modelmeta().custom_metadata_map, str(self.path))
        meta2 = ModelMetadata.from_props(self._g2.get_modelmeta().custom_metadata_map, str(self.ntc_path))
        if self.metadata.role != ROLE_BACKBONE or meta2.role != ROLE_NTC:
            raise ModelMismatchError(
                f"graph roles are {self.metadata.role!r} ({self.path.name}) and {meta2.role!r} "
                f"({self.ntc_path.name}); expected {ROLE_BACKBONE!r} and {ROLE_NTC!r}"
            )
        if self.metadata.model_id != meta2.model_id:
            raise ModelMismatchError(
                f"graphs do not belong together: {self.path.name} has model id {self.metadata.model_id}, "
                f"{self.ntc_path.name} has {meta2.model_id}"
            )
        m = self.metadata
        t, s = m.template_size, m.search_size
        u8, f32 = "tensor(uint8)", "tensor(float)"
        tok = {k: (list(v), f32) for k, v in m.token_shapes.items()}
        _check_io(self._g1, self.path, GRAPH1_INPUTS, GRAPH1_OUTPUTS, {
            "template_tokens": tok["template_tokens"], "search": ([1, s, s, 3], u8),
        }, m.batch)
        if meta2.batch != m.batch:
            raise ModelMismatchError(f"{self.path.name} has batch {m.batch!r} but {self.ntc_path.name} {meta2.batch!r}")
        _check_io(self._g2, self.ntc_path, GRAPH2_INPUTS, GRAPH2_OUTPUTS, {
            "search_tokens": tok["search_tokens"], "dynamic_tokens": tok["dynamic_tokens"],
            "template_static": ([1, t, t, 3], u8), "template_dynamic": ([1, t, t, 3], u8),
        }, m.batch)
        self._out1 = list(GRAPH1_OUTPUTS)
        self._out2 = list(GRAPH2_OUTPUTS)

    def run_graph1(self, template_tokens: np.ndarray, search: np.ndarray) -> dict[str, np.ndarray]:
        """Template tokens (1, N_t, C) float32 and the search crop (1, S, S, 3) uint8 BGR ->
        graph-1 outputs by name."""
        out = self._g1.run(self._out1, {"template_tokens": template_tokens, "search": search})
        return dict(zip(self._out1, out))

    def run_ntc(self, search_tokens: np.ndarray, dynamic_tokens: np.ndarray, template_static: np.ndarray,
                template_dynamic: np.ndarray) -> tuple[float, np.ndarray]:
        """Graph 2: the NTC confidence for graph 1's tokens, and the template tokens of the pair
        (static crop, candidate dynamic crop), which the tracker keeps if it accepts the update."""
        conf, tokens = self._g2.run(self._out2, {
            "search_tokens": search_tokens, "dynamic_tokens": dynamic_tokens,
            "template_static": template_static, "template_dynamic": template_dynamic,
        })
        return float(conf.reshape(-1)[0]), tokens

    def run_ntc_batch(self, search_tokens: np.ndarray, dynamic_tokens: np.ndarray, template_static: np.ndarray,
                      template_dynamic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Graph 2 on a batch (graphs exported with ``--batch dynamic``): confidences (N,) and template tokens (N, ...)."""
        conf, tokens = self._g2.run(self._out2, {
            "search_tokens": search_tokens, "dynamic_tokens": dynamic_tokens,
            "template_static": template_static, "template_dynamic": template_dynamic,
        })
        return conf.reshape(-1), tokens

    @property
    def active_providers(self) -> list[str]:
        return self._g1.get_providers()


def encode_templates(backend, template_static: np.ndarray, template_dynamic: np.ndarray) -> np.ndarray:
    """Template tokens of a crop pair from any backend's graph 2. Used at init, when no search tokens
    exist yet: the NTC inputs get zeros and its confidence is ignored."""
    return backend.run_ntc(*backend.metadata.zero_tokens(), template_static, template_dynamic)[1]


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    """All metadata_props of one ONNX file (for ``matrack-rt info``), without building the pair."""
    sess = _session(Path(path), ["CPUExecutionProvider"], 1)
    meta = dict(sess.get_modelmeta().custom_metadata_map)
    meta["inputs"] = ", ".join(f"{i.name} {i.type} {i.shape}" for i in sess.get_inputs())
    meta["outputs"] = ", ".join(f"{o.name} {o.type} {o.shape}" for o in sess.get_outputs())
    return meta
