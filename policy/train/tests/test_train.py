"""The training pipeline end to end on a tiny recorded run: the run store reader, one training
step per model kind, a resume, and the export through the contract.

Needs the training environment (torch, onnx, onnxruntime, mcap; ``scripts/check`` makes it under
``target/trainenv``) and the ``stageact`` binary (``STAGEACT_BIN``) to record the run with.

    STAGEACT_BIN=target/debug/stageact target/trainenv/bin/python -m unittest discover policy/train/tests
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

from stageact import export, train  # noqa: E402
from stageact.contract import ACTION_NAMES, STATE_NAMES  # noqa: E402
from stageact.data import DataError, choose_labels, decode_run, load_episodes  # noqa: E402

BIN = os.environ.get("STAGEACT_BIN", str(Path(__file__).resolve().parents[3] / "target/debug/stageact"))


class Pipeline(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory(prefix="stageact-train-test-")
        cls.data = Path(cls.tmp.name) / "demos"
        # Seed 3 is latched in the 50 % mix: S1 and S2 in 2.5 s.
        subprocess.run(
            [BIN, "demos", "--n", "1", "--seed", "3", "--timeout", "2.5", "--jobs", "1", "--out", str(cls.data)],
            check=True,
            capture_output=True,
        )
        cls.run_dir = cls.data / "runs" / "1"

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_the_reader_joins_each_tick_to_its_frame_at_model_size(self):
        ep = decode_run(self.run_dir, 120, 160)
        summary = json.loads((self.run_dir / "summary.json").read_text())
        self.assertEqual(ep.seed, 3)
        self.assertEqual(ep.door, summary["truth"]["variant"])
        self.assertEqual(ep.images.shape[1:], (120, 160, 3))
        self.assertEqual(ep.images.dtype, np.uint8)
        self.assertEqual(ep.qpos.shape, (len(ep), len(STATE_NAMES)))
        self.assertEqual(ep.actions.shape, (len(ep), len(ACTION_NAMES)))
        self.assertGreater(len(ep), 60)
        self.assertTrue((ep.stages >= 0).all(), "every acting tick carries the expert's stage")
        self.assertEqual(int(ep.stages[0]), 0, "episodes start in S1")
        # The frames change as the robot turns and walks: not one image repeated.
        self.assertGreater(float(np.abs(ep.images[-1].astype(int) - ep.images[0].astype(int)).mean()), 1.0)

    def test_simulator_runs_carry_the_oracles_stage_as_a_second_label(self):
        run = decode_run(self.run_dir, 60, 80)
        oracle = decode_run(self.run_dir, 60, 80, labels="oracle")
        auto = decode_run(self.run_dir, 60, 80, labels="auto")
        self.assertTrue((oracle.stages >= 0).all(), "the simulator's oracle labels every acting tick")
        np.testing.assert_array_equal(auto.stages, oracle.stages, "auto takes the oracle where the run has it")
        # The expert's own stage and the oracle's agree but for a few ticks around a transition.
        self.assertGreater(float((run.stages == oracle.stages).mean()), 0.9)
        self.assertEqual(set(np.unique(oracle.stages)), {0, 1}, "S1 then S2 in 2.5 s")
        # Ticks without the field (a robot's run): auto falls back to the run's stage, oracle says so.
        run_stages, none = np.array([0, 1, 1], np.int8), np.array([-1, -1, 2], np.int8)
        np.testing.assert_array_equal(choose_labels(run_stages, none, "auto", "r.mcap"), [0, 1, 2])
        with self.assertRaises(DataError) as e:
            choose_labels(run_stages, none, "oracle", "r.mcap")
        self.assertIn("2 of 3 ticks without an `oracle` field (first: acting tick 0", str(e.exception))
        # The cache keeps both: the same cached run gives either labels.
        cache = Path(self.tmp.name) / "cache-labels"
        [cached_run] = load_episodes([self.data], 60, 80, cache, include_failed=True, workers=1, log=lambda *_: None)
        [cached_oracle] = load_episodes([self.data], 60, 80, cache, include_failed=True, workers=1,
                                        log=lambda *_: None, labels="oracle")
        self.assertEqual(len(list(cache.iterdir())), 1, "one cache file for both")
        np.testing.assert_array_equal(cached_run.stages, run.stages)
        np.testing.assert_array_equal(cached_oracle.stages, oracle.stages)

    def test_a_run_that_is_not_a_run_is_named(self):
        with self.assertRaises(DataError) as e:
            decode_run(Path(self.tmp.name), 120, 160)
        self.assertIn("summary.json", str(e.exception))

    def test_failed_runs_are_skipped_unless_asked_and_the_cache_is_reused(self):
        cache = Path(self.tmp.name) / "cache-a"
        with self.assertRaises(DataError) as e:
            load_episodes([self.data], 120, 160, cache, include_failed=False, workers=1, log=lambda *_: None)
        self.assertIn("no usable runs", str(e.exception))
        eps = load_episodes([self.data], 120, 160, cache, include_failed=True, workers=1)
        self.assertEqual(len(eps), 1)
        files = list(cache.glob("*.npz"))
        self.assertEqual(len(files), 1)
        mtime = files[0].stat().st_mtime_ns
        load_episodes([self.data], 120, 160, cache, include_failed=True, workers=1)
        self.assertEqual(files[0].stat().st_mtime_ns, mtime, "decoded once")

    def test_one_step_of_each_model_trains_resumes_and_exports(self):
        for kind in ("stageact", "act", "act-history"):
            with self.subTest(kind=kind):
                out = Path(self.tmp.name) / f"train-{kind}"
                args = ["--data", str(self.data), "--out", str(out), "--kind", kind, "--batch", "8", "--include-failed",
                        "--cache", str(Path(self.tmp.name) / "cache-b"), "--no-progress", "--checkpoint-every", "1",
                        "--d-model", "32", "--history", "2"]
                self.assertEqual(train.main(args + ["--steps", "1"]), 0)
                meta = json.loads((out / "train.json").read_text())
                self.assertEqual(meta["step"], 1)
                self.assertEqual(meta["data"]["seeds"], [3])
                # Resuming: the next call continues at step 1, not from scratch.
                self.assertEqual(train.main(args + ["--steps", "2"]), 0)
                self.assertEqual(json.loads((out / "train.json").read_text())["step"], 2)
                self.assertEqual(len(json.loads((out / "train.json").read_text())["history"]), 2)
                onnx_path = out / f"{kind}.onnx"
                self.assertEqual(export.main(["--checkpoint", str(out / "checkpoint.pt"), "--out", str(onnx_path)]), 0)
                golden = json.loads((out / f"{kind}.golden.json").read_text())
                self.assertEqual(len(golden["cases"]), 2)
                self.assertEqual(np.asarray(golden["cases"][0]["actions"]).shape, (100, 32))
                import onnx

                props = {p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}
                self.assertEqual(props["stageact.num_stages"], "5" if kind == "stageact" else "0")
                self.assertEqual(props.get("stageact.history"), "2" if kind == "act-history" else None)
                training = json.loads(props["stageact.training"])
                self.assertEqual((training["steps"], training["data"]["seeds"]), (2, [3]))
                self.assertIn("git_commit", training)

    def test_the_stage_estimator_reads_the_torques_trains_resumes_and_exports(self):
        from stageact import estimate

        ep = decode_run(self.run_dir, 60, 80)
        effort = estimate.decode_effort(self.run_dir)
        self.assertEqual(effort.shape, (len(ep), len(estimate.EFFORT_NAMES)), "one torque row per acting tick")
        self.assertTrue(np.isfinite(effort).all())
        out = Path(self.tmp.name) / "train-estimator"
        args = ["train", "--data", str(self.data), "--out", str(out), "--batch", "8", "--include-failed",
                "--cache", str(Path(self.tmp.name) / "cache-e"), "--checkpoint-every", "1", "--history", "4"]
        self.assertEqual(estimate.main(args + ["--steps", "1"]), 0)
        self.assertEqual(estimate.main(args + ["--steps", "2"]), 0)
        meta = json.loads((out / "train.json").read_text())
        self.assertEqual((meta["step"], len(meta["history"])), (2, 2), "resumed at step 1, not from scratch")
        onnx_path = out / "estimator.onnx"
        self.assertEqual(estimate.main(["export", "--checkpoint", str(out / "checkpoint.pt"), "--out", str(onnx_path)]), 0)
        import onnx
        import onnxruntime as ort

        props = {p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}
        self.assertEqual(props["stageact.role"], "stage_estimator")
        self.assertEqual(props["stageact.history"], "4")
        self.assertEqual(json.loads(props["stageact.effort_names"])[0], "left_shoulder_pitch")
        golden = json.loads((out / "estimator.golden.json").read_text())
        sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
        for case in golden["cases"]:
            image = np.asarray(case["image_hwc_u8"], np.uint8).transpose(2, 0, 1)[None].astype(np.float32) / 255.0
            got = sess.run(["stage_probs"], {"image": image, "state": np.float32([case["state"]]),
                                             "effort": np.float32([case["effort"]])})[0][0]
            self.assertAlmostEqual(float(got.sum()), 1.0, places=5)
            np.testing.assert_allclose(got, case["stage_probs"], atol=1e-5)

    def test_a_run_without_torques_is_named(self):
        from stageact import estimate

        with self.assertRaises(DataError) as e:
            estimate.decode_effort(Path(self.tmp.name))
        self.assertIn("summary.json", str(e.exception))

    def test_a_shipped_export_comes_back_as_a_checkpoint_that_trains_and_exports_the_same_model(self):
        import onnx
        import onnxruntime as ort
        import torch

        from stageact import import_onnx

        models = Path(__file__).resolve().parents[2] / "models"
        for name in ("stageact_door", "act_history_door"):
            with self.subTest(model=name):
                shipped = models / f"{name}.onnx"
                ckpt = Path(self.tmp.name) / f"import-{name}" / "checkpoint.pt"
                self.assertEqual(import_onnx.main(["--model", str(shipped), "--out", str(ckpt)]), 0)
                state = torch.load(ckpt, weights_only=False)
                self.assertTrue(state["meta"]["frozen_batch_norm"])
                self.assertLess(state["meta"]["imported_from"]["max_abs_diff"], 1e-4)
                kind = state["meta"]["kind"]
                # A step at learning rate 0 from the import, then the export: the shipped function.
                out = Path(self.tmp.name) / f"reimport-{name}"
                args = ["--data", str(self.data), "--out", str(out), "--kind", kind, "--include-failed", "--batch", "4",
                        "--cache", str(Path(self.tmp.name) / "cache-import"), "--no-progress", "--height", "60",
                        "--width", "80", "--init-from", str(ckpt), "--steps", "1", "--lr", "0"]
                if kind == "act-history":
                    args += ["--history", "5"]
                self.assertEqual(train.main(args), 0)
                again = out / f"{name}.onnx"
                self.assertEqual(export.main(["--checkpoint", str(out / "checkpoint.pt"), "--out", str(again)]), 0)
                a = ort.InferenceSession(str(shipped), providers=["CPUExecutionProvider"])
                b = ort.InferenceSession(str(again), providers=["CPUExecutionProvider"])
                rng = np.random.default_rng(1)
                feeds = {i.name: rng.normal(size=[d if isinstance(d, int) else 1 for d in i.shape]).astype(np.float32)
                         for i in a.get_inputs()}
                np.testing.assert_allclose(b.run(None, feeds)[0], a.run(None, feeds)[0], atol=1e-4)
                props = {p.key: p.value for p in onnx.load(str(again)).metadata_props}
                lineage = json.loads(props["stageact.training"])["init_from"]
                self.assertEqual(lineage["imported_from"]["model"], str(shipped))
                self.assertEqual(lineage["imported_from"]["steps"], 4000)
                # With a learning rate the batch norms stay as imported (their statistics are in the
                # weights); everything else moves.
                tuned = Path(self.tmp.name) / f"tuned-{name}"
                moved = args[:]
                moved[moved.index("--out") + 1] = str(tuned)
                moved[moved.index("--lr") + 1] = "1e-3"
                self.assertEqual(train.main(moved), 0)
                after = torch.load(tuned / "checkpoint.pt", weights_only=False)["model"]
                before = state["model"]
                for key in ("policy.backbone.body.1.running_mean", "policy.backbone.body.1.running_var"):
                    self.assertTrue(torch.equal(after[key], before[key]), key)
                self.assertFalse(torch.equal(after["policy.action_head.weight"], before["policy.action_head.weight"]))

    def test_an_export_that_is_not_this_network_is_refused_naming_what_is_missing(self):
        import onnx

        from stageact import import_onnx

        model = onnx.load(str(Path(__file__).resolve().parents[2] / "models" / "act_door.onnx"))
        for init in model.graph.initializer:
            if init.name == "decoder.ff2.bias":
                init.name = "renamed"
        for node in model.graph.node:
            node.input[:] = ["renamed" if i == "decoder.ff2.bias" else i for i in node.input]
        path = Path(self.tmp.name) / "renamed.onnx"
        onnx.save(model, str(path))
        with self.assertRaises(import_onnx.NotAnExport) as e:
            import_onnx.policy_state(onnx.load(str(path)), path)
        self.assertIn("expected one named bias added after it", str(e.exception))
        self.assertIn(str(path), str(e.exception))

    def test_a_fixed_seed_reproduces_the_batches(self):
        eps = load_episodes([self.data], 120, 160, Path(self.tmp.name) / "cache-c", include_failed=True, workers=1)
        cfg = train.Config(num_stages=5)
        stats = train.compute_stats(eps, 0.01, 5)
        import torch

        b = train.Batches(eps, cfg, stats, 4, torch.device("cpu"))
        x, y = b.draw(5, 17, 8), b.draw(5, 17, 8)
        for k in x:
            self.assertTrue(torch.equal(x[k], y[k]), k)
        self.assertFalse(torch.equal(b.draw(5, 18, 8)["images"], x["images"]))

    def test_chunk_within_stage_masks_the_steps_after_the_label_changes(self):
        eps = load_episodes([self.data], 120, 160, Path(self.tmp.name) / "cache-w", include_failed=True, workers=1)
        cfg = train.Config(num_stages=5)
        stats = train.compute_stats(eps, 0.01, 5)
        import torch

        plain = train.Batches(eps, cfg, stats, 0, torch.device("cpu"))
        within = train.Batches(eps, cfg, stats, 0, torch.device("cpu"), within_stage=True)
        e = next(e for e in eps if len(set(e.stages.tolist())) > 1)
        change = int(np.flatnonzero(np.diff(e.stages))[0]) + 1  # first tick of the second stage
        t = max(0, change - 10)
        a0, pad0 = plain.chunk(e, t)
        a1, pad1 = within.chunk(e, t)
        np.testing.assert_array_equal(a0, a1)  # the targets are the same; only the mask differs
        k = change - t
        self.assertFalse(pad1[:k].any())
        self.assertTrue(pad1[k:].all())
        self.assertFalse(pad0[:k].any() or pad0[k : min(len(pad0), len(e) - t)].any())
        # A chunk that starts on the new stage's first tick is not cut there.
        _, pad2 = within.chunk(e, change)
        self.assertFalse(pad2[0])

    def test_chunk_within_stage_is_refused_for_a_model_without_the_stage(self):
        out = Path(self.tmp.name) / "refused"
        rc = train.main(["--data", str(self.data), "--kind", "act", "--out", str(out), "--steps", "1",
                         "--chunk-within-stage", "--no-progress"])
        self.assertEqual(rc, 2)
        self.assertFalse((out / "checkpoint.pt").exists())

    def test_a_fine_tune_of_a_fine_tune_records_where_its_weights_began(self):
        imported = {"checkpoint": "import/checkpoint.pt", "step": 4000, "kind": "stageact",
                    "imported_from": {"model": "../models/stageact_door.onnx", "training": {"steps": 4000, "git_commit": "abc"}}}
        first = {"checkpoint": "v10/checkpoint.pt", "step": 4000, "kind": "stageact", "args": {}, "init_from": imported}
        out = export.lineage(first)
        self.assertEqual(out["checkpoint"], "v10/checkpoint.pt")
        self.assertNotIn("args", out)
        self.assertEqual(out["init_from"]["imported_from"]["model"], "../models/stageact_door.onnx")
        self.assertEqual(out["init_from"]["imported_from"]["steps"], 4000)
        self.assertNotIn("init_from", export.lineage(imported))


if __name__ == "__main__":
    unittest.main()


class WidenToHistory(unittest.TestCase):
    def test_a_widened_act_computes_what_the_act_did_whatever_the_older_observations(self):
        import dataclasses

        import torch

        from stageact.model import Config

        torch.manual_seed(0)
        act_cfg = Config(height=24, width=32, d_model=32, num_stages=0, backbone_channels=(8, 16), n_encoder_layers=1)
        hist_cfg = dataclasses.replace(act_cfg, history=3)
        act = train.Trainer(act_cfg).eval()
        hist = train.Trainer(hist_cfg).eval()
        hist.load_state_dict(train.widen_to_history(act.state_dict(), hist_cfg))  # strict: every weight
        image = torch.rand(2, 3, 3, 24, 32)
        qpos = torch.randn(2, 3, 29)
        with torch.no_grad():
            want = act.policy(image[:, -1], qpos[:, -1])
            got = hist.policy(image, qpos)
            self.assertTrue(torch.allclose(got, want, atol=1e-5), float((got - want).abs().max()))
            # The older observations carry no weight yet; training gives them one.
            other = hist.policy(torch.cat([torch.rand(2, 2, 3, 24, 32), image[:, -1:]], 1),
                                torch.cat([torch.randn(2, 2, 29), qpos[:, -1:]], 1))
            self.assertTrue(torch.allclose(other, want, atol=1e-5))
        with self.assertRaises(ValueError) as e:
            train.widen_to_history(hist.state_dict(), hist_cfg)
        self.assertIn("policy.qpos_proj.weight", str(e.exception))
