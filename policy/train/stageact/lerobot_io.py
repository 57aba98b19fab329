"""Runs as LeRobot datasets, and LeRobot datasets as training data.

    python -m stageact.lerobot_io export --run stageact-data/runs/12 --run … --out DATASET
    python -m stageact.lerobot_io check DATASET
    python -m stageact.lerobot_io inspect DATASET [--map policy/train/mappings/unitree_g1_dex3.json]

``export`` writes one LeRobot episode per recorded run through LeRobot's own dataset API
(``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``; the version is pinned
in ``requirements-lerobot.txt``), at 30 fps, one frame per acting tick of ``/policy/action``:

| feature | what |
| --- | --- |
| ``observation.images.head`` | the JPEG frame the tick saw, decoded (a video, or PNG images with ``--images``) |
| ``observation.state`` | the 29 values the policy saw, with the contract's names |
| ``action`` | the 32 commanded values, with the contract's names |
| ``observation.stage`` | the stage, one-hot over S1…S5 |
| ``stage_index`` | the stage's index within the task, 0–4 |
| ``next.done`` / ``next.success`` | true on the last frame / on the last frame of a successful run |
| ``run_id`` | the run's id in the run store it came from |
| ``observation.environment_state`` | with ``--stage-as-environment-state``: the one-hot again, under the name LeRobot's ACT takes an extra input token from, so ``lerobot-train --policy.type=act`` on the dataset trains a stage-conditioned ACT |

The task text is the same for every frame (``--task``). LeRobot's episode table has no public way
to add a column, so each episode's run, outcome, success, seed and door are also written to
``meta/stageact_runs.jsonl`` (one line per episode index) beside it.

The stage of each frame is the operator's annotation where the run has one (``stages.json``,
written by the run viewer; see :func:`read_annotation`) and the recorded stage otherwise
(``--stages auto``, the default; ``recorded`` or ``annotated`` to insist on one).

For training, :func:`load_lerobot` reads a LeRobot dataset (``python -m stageact.train --lerobot
DIR [--lerobot-map FILE]``) into the trainer's episodes. A dataset in the contract's layout (what
``export`` writes) needs no map; another robot's layout is mapped name by name by a JSON file
(see ``mappings/unitree_g1_dex3.json`` and :class:`Mapping`). A dataset without stage labels is
refused with how to add them.

Errors name the run or dataset, the feature and what was expected.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from .contract import ACTION_NAMES, STAGE_NAMES, STATE_NAMES
from .data import DataError, Episode, frame_of, read_summary, run_ticks

FPS = 30
IMAGE_KEY = "observation.images.head"
DEFAULT_TASK = "open the door"
ANNOTATION_FILE = "stages.json"
RUNS_SIDECAR = "meta/stageact_runs.jsonl"
# LeRobot's default decoder, torchcodec, needs the system's FFmpeg libraries; PyAV's wheel brings
# its own, so reading works on a bare machine.
VIDEO_BACKEND = "pyav"


# ---------------------------------------------------------------------------------------------
# Stage annotations (written by the console's run viewer).


def read_annotation(run_dir: Path) -> list[tuple[int, str]] | None:
    """The operator's stage segments of a run, ``[(first tick, stage), …]`` in tick order, or
    None when the run has none. The file (``<run>/stages.json``, written by ``PUT
    /api/runs/{id}/stages``) is ``{"format": 1, "segments": [{"stage": "S1", "t": 0.0, "tick":
    1}, …]}``: each segment runs from its tick to the next one's."""
    path = run_dir / ANNOTATION_FILE
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not JSON: {e}") from e
    if doc.get("format") != 1:
        raise DataError(f"{path}: field `format`: expected 1, found {doc.get('format')!r}")
    segs = doc.get("segments")
    if not isinstance(segs, list) or not segs:
        raise DataError(f"{path}: field `segments`: expected a non-empty list, found {segs!r:.80}")
    out: list[tuple[int, str]] = []
    for i, s in enumerate(segs):
        stage, tick = s.get("stage"), s.get("tick")
        if stage not in STAGE_NAMES:
            raise DataError(f"{path}: segments[{i}].stage: expected one of {STAGE_NAMES}, found {stage!r}")
        if not isinstance(tick, int) or (out and tick <= out[-1][0]):
            raise DataError(f"{path}: segments[{i}].tick: expected an integer after the previous one's, found {tick!r}")
        out.append((tick, stage))
    return out


def label_ticks(ticks: list[dict], segments: list[tuple[int, str]]) -> list[str]:
    """Each tick's stage under ``segments`` (ticks before the first segment take its stage)."""
    out, j = [], 0
    for t in ticks:
        n = t.get("tick", 0)
        while j + 1 < len(segments) and segments[j + 1][0] <= n:
            j += 1
        out.append(segments[j][1])
    return out


# ---------------------------------------------------------------------------------------------
# Export.


ENV_KEY = "observation.environment_state"


def features(height: int, width: int, video: bool, env_stage: bool = False) -> dict:
    """The exported dataset's features (LeRobot's feature dictionary)."""
    extra = {ENV_KEY: {"dtype": "float32", "shape": (len(STAGE_NAMES),), "names": list(STAGE_NAMES)}} if env_stage else {}
    return extra | {
        IMAGE_KEY: {"dtype": "video" if video else "image", "shape": (height, width, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
        "observation.stage": {"dtype": "float32", "shape": (len(STAGE_NAMES),), "names": list(STAGE_NAMES)},
        "stage_index": {"dtype": "int64", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "run_id": {"dtype": "int64", "shape": (1,), "names": None},
    }


def run_stages(run_dir: Path, ticks: list[dict], mode: str) -> tuple[list[str], str]:
    """The stage of every tick and where it came from (``annotated`` or ``recorded``)."""
    segments = read_annotation(run_dir) if mode in ("auto", "annotated") else None
    if segments is not None:
        return label_ticks(ticks, segments), "annotated"
    if mode == "annotated":
        raise DataError(f"{run_dir}: no {ANNOTATION_FILE} (annotate the run in the run viewer, or use --stages auto)")
    stages = [t.get("stage") for t in ticks]
    missing = [t.get("tick") for t, s in zip(ticks, stages) if s not in STAGE_NAMES]
    if missing:
        raise DataError(
            f"{run_dir}: {len(missing)} acting ticks without a recorded stage (first: tick {missing[0]}); "
            "annotate the run's stages in the run viewer"
        )
    return stages, "recorded"


def export(run_dirs: list[Path], out: Path, repo_id: str, task: str, video: bool, stages: str, log=print,
           env_stage: bool = False) -> dict:
    """Writes ``run_dirs`` as one LeRobot dataset at ``out`` (which must not exist) and returns
    what was written: episodes, frames and where each episode's stages came from."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if out.exists():
        raise DataError(f"{out}: exists (LeRobot writes a new dataset; choose another --out or remove it)")
    # Read every run before writing anything, so a bad run costs no half-written dataset.
    runs = []
    for r in run_dirs:
        summary, _, ticks, frames = run_ticks(r)
        labels, source = run_stages(r, ticks, stages)
        first = Image.open(io.BytesIO(frame_of(ticks[0], frames)))
        runs.append((r, summary, ticks, frames, labels, source, first.size))
    sizes = {size for *_, size in runs}
    if len(sizes) != 1:
        raise DataError(f"camera frames differ in size across the runs ({sorted(sizes)}); export them separately")
    (width, height), = sizes
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=FPS, features=features(height, width, video, env_stage), root=out, robot_type="unitree_g1",
        use_videos=video,
    )
    sidecar = []
    written = {"episodes": 0, "frames": 0, "stages": {}}
    try:
        for i, (r, summary, ticks, frames, labels, source, _) in enumerate(runs):
            outcome = summary.get("outcome") or {}
            truth = summary.get("truth") or {}
            success = outcome.get("success")
            run_id = int(summary.get("id", r.name))
            for k, (t, stage) in enumerate(zip(ticks, labels)):
                img = np.asarray(Image.open(io.BytesIO(frame_of(t, frames))).convert("RGB"), dtype=np.uint8)
                s = STAGE_NAMES.index(stage)
                one_hot = np.zeros(len(STAGE_NAMES), np.float32)
                one_hot[s] = 1.0
                last = k == len(ticks) - 1
                frame = {ENV_KEY: one_hot.copy()} if env_stage else {}
                ds.add_frame(frame | {
                    IMAGE_KEY: img,
                    "observation.state": np.asarray(t["state"], np.float32),
                    "action": np.asarray(t["action"], np.float32),
                    "observation.stage": one_hot,
                    "stage_index": np.array([s], np.int64),
                    "next.done": np.array([last]),
                    "next.success": np.array([last and success is True]),
                    "run_id": np.array([run_id], np.int64),
                    "task": task,
                })
            ds.save_episode()
            sidecar.append({
                "episode_index": i, "run": run_id, "run_dir": str(r), "success": success,
                "outcome": outcome or None, "result": (summary.get("end") or {}).get("result"),
                "stage_source": summary.get("stage_source"), "stages": source,
                "seed": summary.get("episode_seed"), "door": truth.get("variant"),
                "model": (summary.get("model") or {}).get("name"), "started_at": summary.get("started_at"),
            })
            written["episodes"] += 1
            written["frames"] += len(ticks)
            written["stages"][source] = written["stages"].get(source, 0) + 1
            log(f"episode {i}: run {run_id}, {len(ticks)} frames, stages {source}, success {success}")
    except BaseException:
        ds.finalize()
        shutil.rmtree(out, ignore_errors=True)  # a dataset this call began, never one it found
        raise
    ds.finalize()
    with open(out / RUNS_SIDECAR, "w") as f:
        for row in sidecar:
            f.write(json.dumps(row) + "\n")
    return written


# ---------------------------------------------------------------------------------------------
# Import for training.


@dataclass
class Mapping:
    """How a LeRobot dataset's features become the contract's. The JSON file:

    ``{"image": "observation.images.cam_left_high",
       "state": {"feature": "observation.state", "from": {"left_shoulder_pitch": "kLeftShoulderPitch", …},
                 "fill": {"waist_yaw": 0.0}},
       "action": {"feature": "action", "from": {…}, "fill": {"waist_yaw": 0.0, "base_vx": 0.0, …}},
       "stage": {"feature": "stage_index"} | {"feature": "observation.stage"} | {"file": "stages.json"}}``

    ``from`` maps a contract name to the dataset's name for it (the dataset's feature ``names``);
    a contract name not in ``from`` is looked up by its own name, else taken from ``fill``, else
    refused. A stages file (relative to the map) is ``{"<episode index>": [{"frame": 0, "stage":
    "S1"}, …]}``. Without a map: the contract's own names, ``observation.images.head`` and
    ``stage_index`` / ``observation.stage``."""

    image: str = IMAGE_KEY
    state: dict = field(default_factory=lambda: {"feature": "observation.state"})
    action: dict = field(default_factory=lambda: {"feature": "action"})
    stage: dict | None = None
    source: str = "(the contract's layout)"

    @staticmethod
    def load(path: Path) -> "Mapping":
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DataError(f"{path}: {e}") from e
        known = {"image", "state", "action", "stage", "description"}
        extra = set(doc) - known
        if extra:
            raise DataError(f"{path}: unknown fields {sorted(extra)} (expected {sorted(known)})")
        stage = doc.get("stage")
        if stage and "file" in stage:
            stage = {**stage, "file": str((path.parent / stage["file"]).resolve())}
        return Mapping(
            image=doc.get("image", IMAGE_KEY),
            state=doc.get("state", {"feature": "observation.state"}),
            action=doc.get("action", {"feature": "action"}),
            stage=stage,
            source=str(path),
        )


def _names(meta_features: dict, key: str, where: str) -> list[str]:
    ft = meta_features.get(key)
    if ft is None:
        raise DataError(f"{where}: no feature `{key}` (features: {sorted(meta_features)})")
    names = ft.get("names")
    # Some converters write names as [[…]] (one list per axis).
    if isinstance(names, list) and len(names) == 1 and isinstance(names[0], list):
        names = names[0]
    if isinstance(names, dict):  # {"motors": […]}, an older form
        names = next(iter(names.values()))
    if not isinstance(names, list) or len(names) != ft["shape"][0]:
        raise DataError(f"{where}: feature `{key}` has no per-value names (found {names!r:.80}); the map must name them")
    return [str(n) for n in names]


def index_plan(meta_features: dict, spec: dict, contract: list[str], where: str) -> tuple[str, list[int | float]]:
    """For each contract name, the dataset's column index (int) or a fill value (float)."""
    key = spec.get("feature")
    if not key:
        raise DataError(f"{where}: mapping without `feature`")
    names = _names(meta_features, key, where)
    src, fill = spec.get("from", {}), spec.get("fill", {})
    unknown = set(src) - set(contract)
    if unknown:
        raise DataError(f"{where}: `from` names {sorted(unknown)} that are not in the contract")
    plan: list[int | float] = []
    missing = []
    for name in contract:
        theirs = src.get(name, name)
        if theirs in names:
            plan.append(names.index(theirs))
        elif name in fill:
            plan.append(float(fill[name]))
        else:
            missing.append(name if theirs == name else f"{name} (← {theirs})")
    if missing:
        raise DataError(
            f"{where}: feature `{key}` has no value for {len(missing)} contract names: {', '.join(missing[:6])}"
            f"{' …' if len(missing) > 6 else ''} (its names: {names[:4]} …); map them with `from` or give `fill`"
        )
    return key, plan


def _stage_spec(meta_features: dict, mapping: Mapping, where: str) -> dict:
    if mapping.stage is not None:
        return mapping.stage
    for key in ("stage_index", "observation.stage"):
        if key in meta_features:
            return {"feature": key}
    raise DataError(
        f"{where}: no stage labels (no `stage_index` or `observation.stage` feature, and no stages file in the map). "
        "Add them one of three ways: record or import its episodes into the run store (`stageact runs import-mcap`), "
        "mark the stages in the run viewer and export again with `stageact runs export --format lerobot`; or give "
        "a map (--lerobot-map) whose `stage` names a per-frame feature ({\"feature\": \"…\"}, an index 0–4 or a "
        "one-hot over S1…S5); or a stages file ({\"file\": \"stages.json\"} holding {\"<episode>\": [{\"frame\": 0, "
        "\"stage\": \"S1\"}, …]})"
    )


def _apply(plan: list[int | float], values: np.ndarray) -> np.ndarray:
    out = np.empty((len(values), len(plan)), np.float32)
    for j, p in enumerate(plan):
        out[:, j] = values[:, p] if isinstance(p, int) else p
    return out


def _to_hwc_u8(img) -> np.ndarray:
    a = img.numpy() if hasattr(img, "numpy") else np.asarray(img)
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = np.transpose(a, (1, 2, 0))
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    return a


def load_lerobot(root: Path, height: int, width: int, mapping: Mapping, cache_dir: Path, log=print) -> list[Episode]:
    """Every episode of the LeRobot dataset at ``root`` as the trainer's episodes at model size
    (frames resized with PIL's bilinear filter, as the runtime resizes), through LeRobot's own
    ``LeRobotDataset``; decoded once into ``cache_dir``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    where = str(root)
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        raise DataError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    info = json.loads(info_path.read_text())
    feats = info.get("features", {})
    if mapping.image not in feats:
        cams = [k for k, v in feats.items() if v.get("dtype") in ("image", "video")]
        raise DataError(f"{where}: no camera feature `{mapping.image}` (its cameras: {cams}); name one with `image` in the map")
    skey, splan = index_plan(feats, mapping.state, STATE_NAMES, f"{where}: state")
    akey, aplan = index_plan(feats, mapping.action, ACTION_NAMES, f"{where}: action")
    stage = _stage_spec(feats, mapping, where)
    stage_file = None
    if "file" in stage:
        stage_file = json.loads(Path(stage["file"]).read_text())
    elif stage.get("feature") not in feats:
        raise DataError(f"{where}: the map's stage feature `{stage.get('feature')}` is not in the dataset")
    key_text = json.dumps([str(root.resolve()), info_path.stat().st_mtime_ns, height, width, mapping.__dict__], sort_keys=True, default=str)
    key = hashlib.sha256(key_text.encode()).hexdigest()[:16]
    cache_dir.mkdir(parents=True, exist_ok=True)
    ds = None
    episodes = []
    for e in range(int(info["total_episodes"])):
        cached = cache_dir / f"lerobot-{root.name}-{e}-{key}.npz"
        if not cached.exists():
            if ds is None:
                ds = LeRobotDataset(repo_id=info.get("repo_id") or f"local/{root.name}", root=root, video_backend=VIDEO_BACKEND)
            ep = ds.meta.episodes[e]
            lo, hi = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
            states, actions, stages, images = [], [], [], []
            for i in range(lo, hi):
                item = ds[i]
                states.append(np.asarray(item[skey], np.float32))
                actions.append(np.asarray(item[akey], np.float32))
                img = Image.fromarray(_to_hwc_u8(item[mapping.image]))
                if img.size != (width, height):
                    img = img.resize((width, height), Image.Resampling.BILINEAR)
                images.append(np.asarray(img, np.uint8))
                if stage_file is None:
                    v = np.asarray(item[stage["feature"]]).reshape(-1)
                    stages.append(int(v[0]) if v.size == 1 else int(np.argmax(v)))
            if stage_file is not None:
                segs = stage_file.get(str(e))
                if not segs:
                    raise DataError(f"{stage['file']}: no stages for episode {e}")
                stages = label_ticks([{"tick": k} for k in range(hi - lo)],
                                     [(int(s["frame"]), s["stage"]) for s in segs])
                stages = [STAGE_NAMES.index(s) for s in stages]
            st = np.asarray(stages, np.int8)
            if len(st) and (st.min() < 0 or st.max() >= len(STAGE_NAMES)):
                raise DataError(f"{where}: episode {e}: stage outside 0–{len(STAGE_NAMES) - 1} (found {st.min()}…{st.max()})")
            tmp = cached.with_suffix(".tmp.npz")
            np.savez(tmp, images=np.stack(images), qpos=_apply(splan, np.stack(states)),
                     actions=_apply(aplan, np.stack(actions)), stages=st)
            tmp.replace(cached)
        z = np.load(cached)
        episodes.append(Episode(
            run=f"{root}#episode-{e}", seed=None, door=None, success=None, images=z["images"], qpos=z["qpos"],
            actions=z["actions"], stages=z["stages"], oracle=np.full(len(z["stages"]), -1, np.int8),
        ))
    log(f"{root}: {len(episodes)} LeRobot episodes, {sum(len(x) for x in episodes)} frames (map: {mapping.source})")
    return episodes


# ---------------------------------------------------------------------------------------------
# Command line.


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m stageact.lerobot_io", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="recorded runs → a LeRobot dataset")
    e.add_argument("--run", type=Path, action="append", required=True, help="a run directory (<data>/runs/<id>); repeatable")
    e.add_argument("--out", type=Path, required=True, help="the dataset's root (must not exist)")
    e.add_argument("--repo-id", default="stageact/door", help="the dataset's repo id (default stageact/door)")
    e.add_argument("--task", default=DEFAULT_TASK, help=f"the task text (default {DEFAULT_TASK!r})")
    e.add_argument("--images", action="store_true", help="PNG images instead of a video per camera")
    e.add_argument("--stages", choices=("auto", "recorded", "annotated"), default="auto",
                   help="each frame's stage: the run's annotation where it has one, else as recorded (auto, default)")
    e.add_argument("--stage-as-environment-state", action="store_true",
                   help="also write the stage one-hot as observation.environment_state (LeRobot's ACT then takes it)")
    e.add_argument("--json", action="store_true", help="print what was written as JSON")
    c = sub.add_parser("check", help="load a dataset with LeRobotDataset and print its episodes and first/last frames")
    c.add_argument("root", type=Path)
    i = sub.add_parser("inspect", help="how a dataset maps onto the contract (no frames decoded)")
    i.add_argument("root", type=Path)
    i.add_argument("--map", type=Path, default=None)
    args = p.parse_args(argv)
    try:
        if args.cmd == "export":
            log = (lambda m: print(m, file=sys.stderr))
            w = export(args.run, args.out, args.repo_id, args.task, not args.images, args.stages, log=log,
                       env_stage=args.stage_as_environment_state)
            print(json.dumps(w) if args.json else f"{args.out}: {w['episodes']} episodes, {w['frames']} frames, stages {w['stages']}")
        elif args.cmd == "check":
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            ds = LeRobotDataset(repo_id=f"local/{args.root.name}", root=args.root, video_backend=VIDEO_BACKEND)
            print(json.dumps({"episodes": ds.num_episodes, "frames": ds.num_frames, "fps": ds.fps,
                              "features": sorted(ds.features)}))
        else:
            info = json.loads((args.root / "meta" / "info.json").read_text())
            m = Mapping.load(args.map) if args.map else Mapping()
            feats = info["features"]
            _, sp = index_plan(feats, m.state, STATE_NAMES, "state")
            _, ap = index_plan(feats, m.action, ACTION_NAMES, "action")
            print(json.dumps({"state": dict(zip(STATE_NAMES, sp)), "action": dict(zip(ACTION_NAMES, ap)),
                              "stage": _stage_spec(feats, m, str(args.root)), "image": m.image}, indent=1))
    except DataError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
