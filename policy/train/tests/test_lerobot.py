"""Runs as LeRobot datasets and back: recorded expert runs exported with ``stageact runs export
--format lerobot`` (one of them annotated), loaded with LeRobot's own ``LeRobotDataset``, compared
frame by frame with the recordings, and trained on for a step; another robot's layout mapped onto
the contract; a dataset without stages refused.

Needs the LeRobot environment (``policy/train/requirements-lerobot.txt``; the tests are skipped
where ``lerobot`` is not importable) and the ``stageact`` binary (``STAGEACT_BIN``).

    STAGEACT_BIN=target/debug/stageact target/lerobotenv/bin/python -m unittest discover -s policy/train/tests
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stageact import train  # noqa: E402
from stageact.contract import ACTION_NAMES, STAGE_NAMES, STATE_NAMES  # noqa: E402
from stageact.data import DataError, decode_run  # noqa: E402

try:
    import lerobot  # noqa: F401

    HAVE_LEROBOT = True
except ImportError:
    HAVE_LEROBOT = False

BIN = os.environ.get("STAGEACT_BIN", str(Path(__file__).resolve().parents[3] / "target/debug/stageact"))
MAPPINGS = Path(__file__).resolve().parents[1] / "mappings"


@unittest.skipUnless(HAVE_LEROBOT, "lerobot is not installed (pip install -r policy/train/requirements-lerobot.txt)")
class LeRobotRoundTrip(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory(prefix="stageact-lerobot-test-")
        cls.data = Path(cls.tmp.name) / "demos"
        # Seeds 3 and 4 of the 50 % mix, 2.5 s each.
        subprocess.run(
            [BIN, "demos", "--n", "2", "--seed", "3", "--timeout", "2.5", "--jobs", "1", "--out", str(cls.data)],
            check=True,
            capture_output=True,
        )
        # Run 2 annotated as the run viewer saves it (server/src/record/annotation.rs): S1, then
        # S3 from tick 30 on — stages its expert never labelled so.
        (cls.data / "runs" / "2" / "stages.json").write_text(json.dumps({
            "format": 1, "saved_at": "2026-12-18T10:40:00.000Z", "by": "test",
            "segments": [{"stage": "S1", "t": 0.0, "tick": 1}, {"stage": "S3", "t": 1.0, "tick": 30}],
        }))
        cls.out = Path(cls.tmp.name) / "dataset"
        env = {**os.environ, "STAGEACT_LEROBOT_PYTHON": sys.executable}
        cls.export = subprocess.run(
            [BIN, "runs", "export", "--format", "lerobot", "--out", str(cls.out), "--data-dir", str(cls.data)],
            capture_output=True, text=True, env=env,
        )

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_exported_runs_load_back_in_lerobot_frame_for_frame(self):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.assertEqual(self.export.returncode, 0, self.export.stderr[-3000:])
        ds = LeRobotDataset(repo_id="stageact/door", root=self.out, video_backend="pyav")
        runs = [decode_run(self.data / "runs" / str(i), 480, 640) for i in (1, 2)]
        self.assertEqual(ds.num_episodes, 2)
        self.assertEqual(ds.num_frames, sum(len(r) for r in runs))
        self.assertEqual(ds.fps, 30)
        self.assertEqual(ds.features["observation.state"]["names"], STATE_NAMES)
        self.assertEqual(ds.features["action"]["names"], ACTION_NAMES)
        self.assertEqual(ds.features["observation.stage"]["names"], STAGE_NAMES)
        sidecar = [json.loads(line) for line in (self.out / "meta" / "stageact_runs.jsonl").read_text().splitlines()]
        self.assertEqual([r["run"] for r in sidecar], [1, 2])
        self.assertEqual([r["stages"] for r in sidecar], ["recorded", "annotated"])
        for e, run in enumerate(runs):
            summary = json.loads((self.data / "runs" / str(e + 1) / "summary.json").read_text())
            self.assertEqual(sidecar[e]["success"], summary["outcome"]["success"])
            self.assertEqual(sidecar[e]["seed"], summary["episode_seed"])
            ep = ds.meta.episodes[e]
            lo, hi = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
            self.assertEqual(hi - lo, len(run))
            if e == 0:
                expected_stages = run.stages
            else:
                ticks = [t for t in _acting_ticks(self.data / "runs" / "2")]
                expected_stages = np.array([0 if t < 30 else 2 for t in ticks])
            for k, i in ((0, lo), (len(run) - 1, hi - 1)):  # the first and the last frame
                item = ds[i]
                np.testing.assert_array_equal(item["observation.state"].numpy(), run.qpos[k])
                np.testing.assert_array_equal(item["action"].numpy(), run.actions[k])
                self.assertEqual(int(item["stage_index"]), int(expected_stages[k]))
                self.assertEqual(int(np.argmax(item["observation.stage"].numpy())), int(expected_stages[k]))
                self.assertEqual(int(item["run_id"]), e + 1)
                self.assertEqual(item["task"], "open the door")
                self.assertEqual(bool(item["next.done"]), k == len(run) - 1)
                img = (item["observation.images.head"].numpy().transpose(1, 2, 0) * 255.0).round()
                diff = np.abs(img - run.images[k].astype(np.float64)).mean()
                self.assertLess(diff, 4.0, f"episode {e} frame {k}: the video frame is the recorded JPEG's ({diff:.2f}/255)")

    def test_one_training_step_from_the_exported_dataset(self):
        self.assertEqual(self.export.returncode, 0, self.export.stderr[-3000:])
        out = Path(self.tmp.name) / "train-lerobot"
        args = ["--lerobot", str(self.out), "--out", str(out), "--batch", "4", "--steps", "1", "--height", "60",
                "--width", "80", "--d-model", "32", "--cache", str(Path(self.tmp.name) / "cache"), "--no-progress"]
        self.assertEqual(train.main(args), 0)
        meta = json.loads((out / "train.json").read_text())
        self.assertEqual(meta["step"], 1)
        self.assertEqual(meta["data"]["lerobot"], [str(self.out)])
        self.assertEqual(meta["data"]["ticks"], sum(len(decode_run(self.data / "runs" / str(i), 60, 80)) for i in (1, 2)))

    def test_a_second_export_to_the_same_place_is_refused_and_keeps_the_first(self):
        self.assertEqual(self.export.returncode, 0, self.export.stderr[-3000:])
        before = sorted(p.relative_to(self.out) for p in self.out.rglob("*"))
        again = subprocess.run(
            [BIN, "runs", "export", "--format", "lerobot", "--out", str(self.out), "--data-dir", str(self.data)],
            capture_output=True, text=True, env={**os.environ, "STAGEACT_LEROBOT_PYTHON": sys.executable},
        )
        self.assertNotEqual(again.returncode, 0)
        self.assertIn("exists", again.stderr)
        self.assertEqual(sorted(p.relative_to(self.out) for p in self.out.rglob("*")), before)


    def test_lerobot_train_itself_trains_a_stage_conditioned_act_that_exports_to_the_contract(self):
        """The dataset exported with the stage as observation.environment_state, one step of
        LeRobot's own trainer (`lerobot-train`, ACT, ResNet-18 without pretrained weights, small
        transformer), and its checkpoint through the exporter: onnxruntime within 1e-4 of it."""
        from stageact import lerobot_act

        env = {**os.environ, "STAGEACT_LEROBOT_PYTHON": sys.executable}
        ds = Path(self.tmp.name) / "dataset-env"
        r = subprocess.run([BIN, "runs", "export", "--format", "lerobot", "--out", str(ds), "--data-dir", str(self.data),
                            "--runs", "1", "--stage-as-environment-state"], capture_output=True, text=True, env=env)
        self.assertEqual(r.returncode, 0, r.stderr[-3000:])
        out = Path(self.tmp.name) / "lerobot-train"
        train_bin = Path(sys.executable).parent / "lerobot-train"
        r = subprocess.run([str(train_bin), "--dataset.repo_id=stageact/door", f"--dataset.root={ds}",
                            "--dataset.video_backend=pyav", "--policy.type=act", "--policy.device=cpu",
                            "--policy.pretrained_backbone_weights=null", "--policy.push_to_hub=false",
                            "--policy.dim_model=64", "--policy.n_heads=2", "--policy.dim_feedforward=128",
                            "--policy.n_encoder_layers=1", "--policy.n_vae_encoder_layers=1", "--policy.chunk_size=20",
                            "--policy.n_action_steps=20", "--steps=1", "--batch_size=2", "--num_workers=0",
                            "--save_freq=1", "--eval_freq=0", "--wandb.enable=false", f"--output_dir={out}"],
                           capture_output=True, text=True)
        self.assertEqual(r.returncode, 0, r.stdout[-2000:] + r.stderr[-3000:])
        ckpt = out / "checkpoints" / "last" / "pretrained_model"
        cfg = json.loads((ckpt / "config.json").read_text())
        self.assertEqual(cfg["input_features"]["observation.environment_state"]["type"], "ENV")
        info = lerobot_act.export(ckpt, Path(self.tmp.name) / "trained" / "act.onnx", None, None, None, cases=1, seed=5)
        self.assertTrue(info["staged"], "the stage went in as observation.environment_state")
        self.assertLess(info["onnxruntime_vs_lerobot"], 1e-4)
        self.assertEqual((info["height"], info["width"], info["chunk"]), (480, 640, 20))


def _acting_ticks(run_dir: Path) -> list[int]:
    from stageact.data import run_ticks

    return [t["tick"] for t in run_ticks(run_dir)[2]]


@unittest.skipUnless(HAVE_LEROBOT, "lerobot is not installed (pip install -r policy/train/requirements-lerobot.txt)")
class OtherLayouts(unittest.TestCase):
    """A dataset in a Unitree G1 + Dex-3 layout (28 values, the hands' fingers in another order,
    no waist, no base, another camera key), written with LeRobot's own API."""

    @classmethod
    def setUpClass(cls):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        cls.tmp = tempfile.TemporaryDirectory(prefix="stageact-lerobot-map-")
        cls.mapping = json.loads((MAPPINGS / "unitree_g1_dex3.json").read_text())
        # Unitree's order: the arms, then each hand's fingers (the left hand's middle before its index).
        frm = cls.mapping["state"]["from"]
        theirs = [frm[n] for n in STATE_NAMES if n in frm]
        left_hand = [n for n in theirs if n.startswith("kLeftHand")]
        order = [n for n in theirs if "Hand" not in n] + [left_hand[i] for i in (0, 1, 2, 5, 6, 3, 4)] + \
                [n for n in theirs if n.startswith("kRightHand")]
        cls.names = order
        cls.root = Path(cls.tmp.name) / "g1_dex3"
        feats = {
            "observation.images.cam_left_high": {"dtype": "image", "shape": (48, 64, 3), "names": ["height", "width", "channel"]},
            "observation.state": {"dtype": "float32", "shape": (28,), "names": [order]},
            "action": {"dtype": "float32", "shape": (28,), "names": [order]},
        }
        ds = LeRobotDataset.create(repo_id="test/g1_dex3", fps=30, features=feats, root=cls.root,
                                   robot_type="Unitree_G1_Dex3", use_videos=False)
        rng = np.random.default_rng(0)
        cls.values = []
        for _ in range(2):
            ep = []
            for _ in range(6):
                v = rng.normal(size=28).astype(np.float32)
                ep.append(v)
                ds.add_frame({"observation.images.cam_left_high": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                              "observation.state": v, "action": v + 1, "task": "pick"})
            ds.save_episode()
            cls.values.append(np.stack(ep))
        ds.finalize()

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def _map(self, **extra) -> Path:
        path = Path(self.tmp.name) / f"map-{len(extra)}.json"
        path.write_text(json.dumps({**self.mapping, **extra}))
        return path

    def test_a_dataset_without_stages_is_refused_with_how_to_add_them(self):
        from stageact.lerobot_io import Mapping, load_lerobot

        with self.assertRaises(DataError) as e:
            load_lerobot(self.root, 24, 32, Mapping.load(self._map()), Path(self.tmp.name) / "cache")
        msg = str(e.exception)
        self.assertIn("no stage labels", msg)
        self.assertIn("stageact runs import-mcap", msg)
        self.assertIn('{"file": "stages.json"', msg)

    def test_the_map_puts_every_value_under_its_contract_name(self):
        from stageact.lerobot_io import Mapping, load_lerobot

        stages = Path(self.tmp.name) / "stages.json"
        stages.write_text(json.dumps({"0": [{"frame": 0, "stage": "S1"}, {"frame": 3, "stage": "S2"}],
                                      "1": [{"frame": 0, "stage": "S4"}]}))
        eps = load_lerobot(self.root, 24, 32, Mapping.load(self._map(stage={"file": str(stages)})),
                           Path(self.tmp.name) / "cache")
        self.assertEqual([len(e) for e in eps], [6, 6])
        np.testing.assert_array_equal(eps[0].stages, [0, 0, 0, 1, 1, 1])
        np.testing.assert_array_equal(eps[1].stages, [3] * 6)
        self.assertEqual(eps[0].images.shape, (6, 24, 32, 3))
        for contract_name, theirs in self.mapping["state"]["from"].items():
            col = STATE_NAMES.index(contract_name)
            np.testing.assert_array_equal(eps[1].qpos[:, col], self.values[1][:, self.names.index(theirs)], contract_name)
            np.testing.assert_array_equal(eps[1].actions[:, col], self.values[1][:, self.names.index(theirs)] + 1)
        # What the robot did not have is the map's fill.
        self.assertTrue((eps[0].qpos[:, STATE_NAMES.index("waist_yaw")] == 0).all())
        for name in ("base_vx", "base_vy", "base_yaw_rate"):
            self.assertTrue((eps[0].actions[:, ACTION_NAMES.index(name)] == 0).all())

    def test_a_name_the_map_cannot_find_is_named(self):
        from stageact.lerobot_io import Mapping, load_lerobot

        broken = json.loads(json.dumps(self.mapping))
        broken["state"]["from"]["left_elbow"] = "kLeftElbowTypo"
        path = Path(self.tmp.name) / "broken.json"
        path.write_text(json.dumps(broken))
        with self.assertRaises(DataError) as e:
            load_lerobot(self.root, 24, 32, Mapping.load(path), Path(self.tmp.name) / "cache")
        self.assertIn("left_elbow (← kLeftElbowTypo)", str(e.exception))


@unittest.skipUnless(HAVE_LEROBOT, "lerobot is not installed (pip install -r policy/train/requirements-lerobot.txt)")
class ActExport(unittest.TestCase):
    """A randomly initialised LeRobot ACTPolicy checkpoint, saved as lerobot-train saves one,
    exported to the contract: onnxruntime through the contract agrees with LeRobot's own chunk."""

    @classmethod
    def setUpClass(cls):
        from stageact import lerobot_act

        cls.tmp = tempfile.TemporaryDirectory(prefix="stageact-lerobot-act-")
        cls.act = lerobot_act
        cls.staged = Path(cls.tmp.name) / "staged"
        cls.plain = Path(cls.tmp.name) / "plain"
        lerobot_act.random_checkpoint(cls.staged, "tiny", staged=True, seed=1)
        lerobot_act.random_checkpoint(cls.plain, "tiny", staged=False, seed=2)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_a_stage_conditioned_policy_exports_with_lerobots_chunk(self):
        import onnx

        out = Path(self.tmp.name) / "out" / "staged.onnx"
        info = self.act.export(self.staged, out, None, None, None, cases=2, seed=3)
        self.assertLess(info["onnxruntime_vs_lerobot"], 1e-4)
        self.assertEqual(info["select_action_vs_chunk"], 0.0)
        self.assertTrue(info["staged"])
        props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
        self.assertEqual(props["stageact.num_stages"], "5")
        self.assertEqual(json.loads(props["stageact.state_names"]), STATE_NAMES)
        self.assertEqual(json.loads(props["stageact.norm.qpos"])["mode"], "mean_std")
        self.assertEqual(json.loads(props["stageact.norm.stage"])["mode"], "identity", "ACT leaves ENV unnormalised")
        self.assertEqual([i.name for i in onnx.load(str(out)).graph.input], ["image", "qpos", "stage"])
        golden = json.loads((out.parent / "staged.golden.json").read_text())
        self.assertEqual(len(golden["cases"]), 2)
        self.assertEqual(len(golden["cases"][0]["actions"]), 20)
        # The stage input is used: another stage, another chunk (LeRobot's own policy says so).
        policy, pre, post = self.act.load(self.staged)
        d = self.act.describe(policy)
        img = np.full((96, 128, 3), 128, np.uint8)
        q = np.zeros(29, np.float32)
        a, _ = self.act.lerobot_chunk(policy, pre, post, d, img, q, np.eye(5, dtype=np.float32)[0])
        b, _ = self.act.lerobot_chunk(policy, pre, post, d, img, q, np.eye(5, dtype=np.float32)[3])
        self.assertGreater(float(np.abs(a - b).max()), 1e-3)

    def test_a_policy_without_the_stage_exports_without_a_stage_input(self):
        import onnx

        out = Path(self.tmp.name) / "out" / "plain.onnx"
        info = self.act.export(self.plain, out, None, None, None, cases=1, seed=3)
        self.assertLess(info["onnxruntime_vs_lerobot"], 1e-4)
        self.assertFalse(info["staged"])
        self.assertEqual([i.name for i in onnx.load(str(out)).graph.input], ["image", "qpos"])

    def test_what_the_contract_cannot_carry_is_refused_by_name(self):
        with self.assertRaises(self.act.ExportError) as e:
            self.act.export(Path(self.tmp.name) / "nowhere", Path(self.tmp.name) / "x.onnx", None, None, None, 1, 0)
        self.assertIn("no config.json", str(e.exception))
        # Two cameras: the contract has one head camera.
        two = Path(self.tmp.name) / "two-cameras"
        import shutil

        shutil.copytree(self.plain, two)
        cfg = json.loads((two / "config.json").read_text())
        cfg["input_features"]["observation.images.wrist"] = cfg["input_features"]["observation.images.head"]
        (two / "config.json").write_text(json.dumps(cfg))
        with self.assertRaises(Exception) as e:
            self.act.export(two, Path(self.tmp.name) / "two.onnx", None, None, None, 1, 0)
        self.assertIn("2 cameras", str(e.exception))


if __name__ == "__main__":
    unittest.main()
