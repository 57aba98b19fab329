"""Training data from recorded runs: the console's run store, read directly.

A data directory holds ``runs/<id>/summary.json`` and ``runs/<id>/run.mcap`` (what ``stageact
demos`` and ``stageact serve`` write). Per running tick the MCAP's ``/policy/action`` channel
(JSON) carries the model state, the action, the stage and the id of the camera frame the loop had
at that tick; ``/camera/head`` carries each frame as ``foxglove.CompressedImage`` (protobuf, the
original JPEG bytes) with the frame id as the message sequence. The frames are decoded with PIL
and resized with PIL's bilinear filter (what the runtime's ``pil_bilinear`` reproduces) to the
model's size, once: each run becomes a cached ``.npz`` of uint8 frames at model size beside the
states, actions and stage indices, keyed by the run's MCAP size and modification time, so a
training run never decodes a JPEG.

Errors name the run, the channel and what was expected.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from .contract import ACTION_NAMES, STAGE_NAMES, STATE_NAMES

ACTION_TOPIC = "/policy/action"
CAMERA_TOPIC = "/camera/head"
CACHE_VERSION = 2


class DataError(Exception):
    """A run that cannot be used, with what was wrong."""


@dataclass
class Episode:
    """One run at model size: ``images`` [T, H, W, 3] u8, ``qpos`` [T, 29], ``actions`` [T, 32],
    ``stages`` [T] (0-based index, -1 when the tick had none): the labels asked for (see
    :func:`choose_labels`); ``oracle`` [T] the simulator oracle's stage as recorded (-1 where the
    tick has none: a robot's run, or one recorded before the oracle was kept)."""

    run: str
    seed: int | None
    door: str | None
    success: bool | None
    images: np.ndarray
    qpos: np.ndarray
    actions: np.ndarray
    stages: np.ndarray
    oracle: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.qpos)


def _protobuf_image(data: bytes) -> bytes:
    """The JPEG bytes (field 2) of a serialised ``foxglove.CompressedImage``."""
    i, n = 0, len(data)

    def varint() -> int:
        nonlocal i
        shift = value = 0
        while True:
            if i >= n:
                raise DataError("CompressedImage: varint past the end")
            b = data[i]
            i += 1
            value |= (b & 0x7F) << shift
            if b < 0x80:
                return value
            shift += 7

    while i < n:
        key = varint()
        field, wire = key >> 3, key & 7
        if wire == 0:
            varint()
        elif wire == 2:
            length = varint()
            if i + length > n:
                raise DataError(f"CompressedImage: field {field} runs past the end")
            if field == 2:
                return data[i : i + length]
            i += length
        else:
            raise DataError(f"CompressedImage: field {field} has unsupported wire type {wire}")
    raise DataError("CompressedImage without data (field 2)")


def read_summary(run_dir: Path) -> dict:
    path = run_dir / "summary.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as e:
        raise DataError(f"{path}: missing (not a run directory?)") from e
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not JSON: {e}") from e


LABELS = ("run", "oracle", "auto")


def choose_labels(run_stages: np.ndarray, oracle: np.ndarray, labels: str, where: str) -> np.ndarray:
    """Each tick's stage label: the run's stage (``run``: what the policy was given), the
    simulator oracle's (``oracle``: an error naming ``where`` if a tick has none), or ``auto``:
    the oracle's where the tick has one, else the run's."""
    if labels == "run":
        return run_stages
    if labels == "oracle":
        missing = np.flatnonzero(oracle < 0)
        if len(missing):
            raise DataError(
                f"{where}: {ACTION_TOPIC}: {len(missing)} of {len(oracle)} ticks without an `oracle` field (first: "
                f"acting tick {missing[0]}; a robot's run, or recorded before the simulator's oracle was kept); "
                "use labels run or auto"
            )
        return oracle
    if labels == "auto":
        return np.where(oracle >= 0, oracle, run_stages).astype(run_stages.dtype)
    raise ValueError(f"labels: expected one of {LABELS}, found {labels!r}")


def run_ticks(run_dir: Path) -> tuple[dict, Path, list[dict], dict[int, bytes]]:
    """One run's acting ticks and camera frames as recorded: the summary, the MCAP's path, every
    ``/policy/action`` message that carries an action (JSON, in order; checked against the
    contract's names) and the JPEG bytes of each ``/camera/head`` frame by sequence."""
    from mcap.reader import make_reader

    summary = read_summary(run_dir)
    mcap_path = run_dir / summary.get("recording", {}).get("file", "run.mcap")
    ticks: list[dict] = []
    frames: dict[int, bytes] = {}
    try:
        with open(mcap_path, "rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(topics=[ACTION_TOPIC, CAMERA_TOPIC]):
                if channel.topic == ACTION_TOPIC:
                    ticks.append(json.loads(message.data))
                else:
                    frames[message.sequence] = _protobuf_image(message.data)
    except FileNotFoundError as e:
        raise DataError(f"{mcap_path}: missing") from e
    except Exception as e:  # the mcap reader's own errors name what is wrong with the file
        if isinstance(e, DataError):
            raise DataError(f"{mcap_path}: {e}") from e
        raise DataError(f"{mcap_path}: not a readable MCAP: {e}") from e
    ticks = [t for t in ticks if t.get("action")]  # arming and paused ticks carry no action
    if not ticks:
        raise DataError(f"{mcap_path}: channel {ACTION_TOPIC} has no tick with an action (the run never ran)")
    first = ticks[0]
    for key, expected in (("state_names", STATE_NAMES), ("action_names", ACTION_NAMES)):
        if first.get(key) != expected:
            raise DataError(
                f"{mcap_path}: {ACTION_TOPIC} field `{key}`: expected the contract's {len(expected)} names "
                f"({expected[0]} …), found {first.get(key)!r:.120}"
            )
    for t in ticks:
        if t.get("frame_id") is None:
            raise DataError(
                f"{mcap_path}: {ACTION_TOPIC} tick {t.get('tick')}: no `frame_id` (recorded before frame ids were "
                "kept; re-record it with this version)"
            )
        if len(t["action"]) != len(ACTION_NAMES):
            raise DataError(
                f"{mcap_path}: {ACTION_TOPIC} tick {t.get('tick')}: expected {len(ACTION_NAMES)} actions, "
                f"found {len(t['action'])} (a tick without an action?)"
            )
        if (t["frame_id"] & 0xFFFFFFFF) not in frames:
            raise DataError(
                f"{mcap_path}: tick {t.get('tick')} saw frame {t['frame_id']}, which {CAMERA_TOPIC} does not hold"
            )
    return summary, mcap_path, ticks, frames


def frame_of(tick: dict, frames: dict[int, bytes]) -> bytes:
    """The JPEG a tick saw (see :func:`run_ticks`)."""
    return frames[tick["frame_id"] & 0xFFFFFFFF]


def decode_run(run_dir: Path, height: int, width: int, labels: str = "run") -> Episode:
    """Reads one run's MCAP and returns it at model size (no cache); ``labels``: see
    :func:`choose_labels`."""
    summary, mcap_path, ticks, frames = run_ticks(run_dir)
    qpos, actions, stages, oracle, images = [], [], [], [], []
    last: np.ndarray | None = None
    cache: dict[int, np.ndarray] = {}
    for t in ticks:
        seq = t["frame_id"] & 0xFFFFFFFF
        if seq not in cache:
            img = Image.open(io.BytesIO(frames[seq])).convert("RGB")
            if img.size != (width, height):
                img = img.resize((width, height), Image.Resampling.BILINEAR)
            cache = {seq: np.asarray(img, dtype=np.uint8)}
        last = cache[seq]
        images.append(last)
        qpos.append(t["state"])
        actions.append(t["action"])
        stage, truth_stage = t.get("stage"), t.get("oracle")
        stages.append(STAGE_NAMES.index(stage) if stage in STAGE_NAMES else -1)
        oracle.append(STAGE_NAMES.index(truth_stage) if truth_stage in STAGE_NAMES else -1)
    truth = summary.get("truth") or {}
    outcome = summary.get("outcome") or {}
    return Episode(
        run=str(run_dir),
        seed=summary.get("episode_seed"),
        door=truth.get("variant"),
        success=outcome.get("success", truth.get("success")),
        images=np.stack(images),
        qpos=np.asarray(qpos, np.float32),
        actions=np.asarray(actions, np.float32),
        stages=choose_labels(np.asarray(stages, np.int8), np.asarray(oracle, np.int8), labels, str(mcap_path)),
        oracle=np.asarray(oracle, np.int8),
    )


def _cache_key(run_dir: Path, height: int, width: int) -> str:
    st = (run_dir / "run.mcap").stat()
    text = f"{CACHE_VERSION}:{run_dir.resolve()}:{st.st_size}:{st.st_mtime_ns}:{height}x{width}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _load_one(args: tuple[Path, int, int, Path]) -> tuple[Path, Path]:
    run_dir, height, width, cache_dir = args
    out = cache_dir / f"{run_dir.name}-{_cache_key(run_dir, height, width)}.npz"
    if not out.exists():
        ep = decode_run(run_dir, height, width)
        tmp = out.with_suffix(f".tmp{os.getpid()}.npz")
        np.savez(
            tmp,
            images=ep.images,
            qpos=ep.qpos,
            actions=ep.actions,
            stages=ep.stages,
            oracle=ep.oracle,
            meta=np.array(json.dumps({"run": ep.run, "seed": ep.seed, "door": ep.door, "success": ep.success})),
        )
        tmp.replace(out)
    return run_dir, out


def run_dirs(data_dirs: list[Path]) -> list[Path]:
    """Every run under each data directory (``DIR/runs/<id>``, or ``DIR`` itself a runs folder)."""
    out = []
    for d in data_dirs:
        runs = d / "runs" if (d / "runs").is_dir() else d
        if not runs.is_dir():
            raise DataError(f"{d}: not a data directory (expected {d}/runs/<id>/summary.json)")
        ids = sorted((p for p in runs.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))
        if not ids:
            raise DataError(f"{runs}: no runs (expected <id>/summary.json and run.mcap; record some with stageact demos)")
        out += ids
    return out


def load_episodes(
    data_dirs: list[Path],
    height: int,
    width: int,
    cache_dir: Path,
    include_failed: bool = False,
    seeds: set[int] | None = None,
    workers: int = 2,
    log=print,
    labels: str = "run",
) -> list[Episode]:
    """Every usable run (stage labels on every tick; successful unless ``include_failed``),
    decoded once into ``cache_dir`` and loaded from there. ``labels``: which stage labels each
    tick (see :func:`choose_labels`); a policy trains on ``run``, what it was given."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    chosen = []
    skipped: dict[str, int] = {}
    for r in run_dirs(data_dirs):
        s = read_summary(r)
        status = s.get("status")
        success = (s.get("outcome") or {}).get("success")
        if status != "complete":
            skipped[f"recording {status}"] = skipped.get(f"recording {status}", 0) + 1
            continue
        if not include_failed and success is not True:
            skipped["not a success"] = skipped.get("not a success", 0) + 1
            continue
        if seeds is not None and s.get("episode_seed") not in seeds:
            continue
        chosen.append(r)
    if not chosen:
        raise DataError(f"{', '.join(map(str, data_dirs))}: no usable runs (skipped: {skipped or 'none'})")
    if skipped:
        log(f"skipped runs: {skipped}")
    jobs = [(r, height, width, cache_dir) for r in chosen]
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(workers) as pool:
            files = list(pool.map(_load_one, jobs))
    else:
        files = [_load_one(j) for j in jobs]
    episodes = []
    for run_dir, f in files:
        z = np.load(f)
        meta = json.loads(str(z["meta"]))
        ep = Episode(
            run=str(run_dir),
            seed=meta["seed"],
            door=meta["door"],
            success=meta["success"],
            images=z["images"],
            qpos=z["qpos"],
            actions=z["actions"],
            stages=z["stages"],
            # Caches made before the oracle was read: their runs were recorded without it.
            oracle=z["oracle"] if "oracle" in z.files else np.full(len(z["stages"]), -1, np.int8),
        )
        ep.stages = choose_labels(ep.stages, ep.oracle, labels, str(run_dir))
        if (ep.stages < 0).any():
            raise DataError(f"{run_dir}: {int((ep.stages < 0).sum())} ticks without a stage label")
        episodes.append(ep)
    return episodes
