"""The one policy evaluation (`rpod ship`, `rpod report`), the visited-states sampler and the paper report."""

import json
import shutil

import numpy as np
import torch

from rpod.control.baseline import BaselineController
from rpod.dynamics.initial import initial_states
from rpod.sim.evaluation import evaluate_policy
from rpod.sim.montecarlo import simulate, summarize, visited_states


def test_evaluate_policy_flies_each_case_from_its_initial_states(sc):
    """The policy column is the given controller, the baseline column the baseline, each from the case's own
    initial states. As the policy, a coasting controller (zero command): its runs are straight lines
    r0 + v0 t, an analytic reference independent of the code under test."""
    cases = (("test", 3, 11), ("nominal", 1, 0))

    def coast(x):
        return np.zeros((len(x), 6))
    ev = evaluate_policy(coast, sc, cases)
    assert list(ev) == ["test", "nominal"]
    base = BaselineController(sc)
    for rng, runs, seed in cases:
        x0 = initial_states(sc, rng, runs, seed)
        e = ev[rng]
        assert (e.runs, e.seed) == (runs, seed)
        t = sc.dt * np.arange(sc.test_steps + 1)
        line = x0[:, None, 0:3] + x0[:, None, 3:6] * t[None, :, None]
        np.testing.assert_allclose(e.policy.states[:, :, 0:3], line, rtol=0, atol=1e-9)
        assert not e.policy.docked.any()
        np.testing.assert_array_equal(e.baseline.states, simulate(base, x0, sc, sc.test_episode_s).states)
        assert e.baseline.docked.all()
        s = e.summary(sc)
        assert s["policy"]["docked"] == 0 and s["baseline"]["docked"] == runs and (s["runs"], s["seed"]) == (runs, seed)


def test_visited_states_are_the_finite_states_of_the_runs(sc):
    base = BaselineController(sc)
    x0 = initial_states(sc, "train", 2, 5)
    res = simulate(base, x0, sc, sc.test_episode_s)
    vis = visited_states(base, x0, sc)
    assert vis.shape == (int((res.lengths + 1).sum()), 13) and np.isfinite(vis).all()
    np.testing.assert_array_equal(vis[0], x0[0])  # run 0 first, from its initial state
    np.testing.assert_array_equal(vis[: res.lengths[0] + 1], res.states[0, : res.lengths[0] + 1])


def test_paper_report_tables_are_the_policy_monte_carlo(small_policy, sc, tmp_path):
    from rpod.train.paper_report import build_report
    from rpod.train.policy import TorchPolicyController

    res = build_report(small_policy, tmp_path / "rep", runs=3, seed=9, optimal_dir=tmp_path / "none")
    ctrl = TorchPolicyController(small_policy)
    ref = summarize(simulate(ctrl, initial_states(ctrl.sc, "test", 3, 9), ctrl.sc, ctrl.sc.test_episode_s), ctrl.sc)
    on_disk = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert on_disk["monte_carlo"]["policy"] == json.loads(json.dumps(ref)) == json.loads(json.dumps(
        res["monte_carlo"]["policy"]))
    for f in res["figures"].values():
        assert f.endswith(".png") and (tmp_path / "rep" / f.split("/")[-1]).stat().st_size > 1000
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "## Monte Carlo test (3 runs" in text and "| rpod policy |" in text and "| paper policy |" in text


def test_learning_curves_are_copied_when_present(tmp_path):
    from rpod.train.curves import KL_PNG, SCORES_PNG, copy_learning_curves

    src, dst = tmp_path / "run", tmp_path / "model"
    src.mkdir()
    dst.mkdir()
    (src / KL_PNG).write_bytes(b"kl-figure")
    assert copy_learning_curves(src, dst) == [dst / KL_PNG]
    assert (dst / KL_PNG).read_bytes() == b"kl-figure" and not (dst / SCORES_PNG).exists()


def test_model_card_results_are_the_policy_and_baseline_monte_carlo(small_policy, tmp_path, monkeypatch):
    from rpod.train import model_card
    from rpod.train.checkpoint import load_policy
    from rpod.train.policy import TorchPolicyController

    cases = (("test", 3, 4), ("edge", 128, 0), ("train", 2, 5))
    monkeypatch.setattr(model_card, "EVALUATIONS", cases)  # the card's ranges, fewer runs
    run = tmp_path / "run"  # a run folder: its policy file and history
    run.mkdir()
    shutil.copyfile(small_policy, run / "policy.pt")
    (run / "history.json").write_text('[{"update": 1, "env_steps": 1536, "wall_time_s": 1.0, "episodes": 96}]')
    (run / "imitation.json").write_text(json.dumps({"expert": "guidance", "iterations": [
        {"iteration": 0, "samples": 100, "mse": 4e-3, "wall_time_s": 1.0},
        {"iteration": 1, "samples": 250, "mse": 1e-4, "wall_time_s": 2.5}]}))
    info = model_card.write_model_card(run, tmp_path / "model")
    ctrl = TorchPolicyController(small_policy)
    base = BaselineController(ctrl.sc)
    for rng, runs, seed in cases:
        x0 = initial_states(ctrl.sc, rng, runs, seed)
        got = info["results"][rng]
        assert (got["runs"], got["seed"]) == (runs, seed)
        assert got["policy"] == summarize(simulate(ctrl, x0, ctrl.sc, ctrl.sc.test_episode_s), ctrl.sc)
        assert got["baseline"] == summarize(simulate(base, x0, ctrl.sc, ctrl.sc.test_episode_s), ctrl.sc)
    assert info["machine"] == load_policy(small_policy).meta["machine"]  # the training machine, from the file
    card = (tmp_path / "model" / "MODEL_CARD.md").read_text()
    assert f"- Machine: {info['machine']};" in card and "| edge (128, 0) |" in card
    # the run's warm start by imitation, from its own record; a run without one says nothing of it
    assert "- Warm start: DAgger of the `guidance` controller into the actor" in card and "1 iterations" in card
    assert "250 labelled states" in card and "rms 1.0 % of the actuator limits" in card
    # whether the actor fitted on measured states, from the run's imitation_nav_noise
    for noise, says in ((0.0, False), (1.0, True)):
        text = model_card.render_card({**info, "train_config": {**info["train_config"], "imitation_nav_noise": noise}})
        assert ("into the actor (the actor on measured states: 1 x the [dispersions] navigation errors" in text) is says
    assert "Warm start" not in model_card.render_card({k: v for k, v in info.items() if k != "imitation"})


def test_shipping_over_another_policy_keeps_it_in_the_history(small_policy, tmp_path, monkeypatch):
    from rpod.train import model_card
    from rpod.train.checkpoint import load_policy
    from rpod.train.policy import TorchPolicyController
    from rpod.train.session import train_smoke_policy

    monkeypatch.setattr(model_card, "EVALUATIONS", (("test", 2, 4), ("edge", 2, 0), ("train", 2, 5)))
    monkeypatch.setattr(model_card, "REMEASURE", ("test", 3, 7))
    other = train_smoke_policy(tmp_path / "other", seed=1)
    model = tmp_path / "model"
    runs = []
    for i, pol in enumerate((small_policy, other)):
        run = tmp_path / f"run{i}"
        run.mkdir()
        shutil.copyfile(pol, run / "policy.pt")
        (run / "history.json").write_text('[{"update": 1, "env_steps": 1536, "wall_time_s": 1.0, "episodes": 96}]')
        runs.append(run)
    first = model_card.write_model_card(runs[0], model)
    assert first["history"] == [] and "## History" not in (model / "MODEL_CARD.md").read_text()
    old_card = (model / "MODEL_CARD.md").read_text()
    second = model_card.write_model_card(runs[1], model, force=True)
    tag = first["sha256"][:12]
    assert load_policy(model / "policy.pt").sha256 == second["sha256"] != first["sha256"]
    assert (model / "history" / tag / "MODEL_CARD.md").read_text() == old_card
    assert load_policy(model / "history" / tag / "policy.pt").sha256 == first["sha256"]
    [h] = second["history"]
    assert h["sha256"] == first["sha256"] and h["as_shipped"]["test"] == first["results"]["test"]["policy"]
    # re-measured: the old file flown on REMEASURE under the new file's scenario (with its constraints)
    ctrl = TorchPolicyController(model / "history" / tag / "policy.pt", TorchPolicyController(other).sc)
    expect = summarize(simulate(ctrl, initial_states(ctrl.sc, "test", 3, 7), ctrl.sc, ctrl.sc.test_episode_s), ctrl.sc)
    assert h["remeasured"]["policy"] == expect and "constraints" in expect
    card = (model / "MODEL_CARD.md").read_text()
    assert "## History" in card and f"`{tag}` re-measured" in card
    fov = expect["constraints"]["fov"]
    assert "| fov violated (runs) | " in card and f"{fov['runs_violated']}/3" in card
    # shipping the same file again keeps the history as it is; a cached re-measurement written before a
    # table row existed is measured again
    cache = model / "history" / tag / "remeasured.json"
    stale = json.loads(cache.read_text())
    del stale["policy"]["thrust_euclid_Ns"]
    cache.write_text(json.dumps(stale))
    third = model_card.write_model_card(runs[1], model, force=True)
    assert third["history"] == second["history"]
    assert "thrust_euclid_Ns" in json.loads(cache.read_text())["policy"]
    assert json.loads((model / "history" / "index.json").read_text()) == [tag]
    # the same weights re-trained (another file: only the metadata differs) replace the file, not the history
    obj = torch.load(runs[1] / "policy.pt", weights_only=False)
    obj["meta"]["wall_time_s"] += 1.0
    rerun = tmp_path / "rerun"
    shutil.copytree(runs[1], rerun)
    torch.save(obj, rerun / "policy.pt")
    fourth = model_card.write_model_card(rerun, model, force=True)
    assert fourth["sha256"] != second["sha256"] and load_policy(model / "policy.pt").sha256 == fourth["sha256"]
    assert fourth["history"] == second["history"]
    assert json.loads((model / "history" / "index.json").read_text()) == [tag]
    # a file with one weight changed is another policy: it is kept
    obj["actor"]["log_std"] = obj["actor"]["log_std"] + 1.0
    torch.save(obj, rerun / "policy.pt")
    fifth = model_card.write_model_card(rerun, model, force=True)
    assert [h["sha256"] for h in fifth["history"]] == [first["sha256"], fourth["sha256"]]


def test_card_command_names_total_steps_only_for_a_run_not_stopped_by_the_table():
    from rpod.train.model_card import _train_command

    cfg = {"num_envs": 512, "rollout_steps": 64, "total_steps": 10_000_000}
    base = "rpod train --config configs/apollo.toml --out runs/x --seed 1"
    assert _train_command("configs/apollo.toml", "runs/x", 1, cfg, 9_994_240) == base  # 305 full updates
    assert _train_command("configs/apollo.toml", "runs/x", 1, cfg, 6_553_600) == base + " --total-steps 6553600"
    assert _train_command("configs/apollo.toml", "runs/x", 1, cfg, None) == base
    assert _train_command("configs/apollo.toml", "runs/x", 1, cfg, 13_107_200) == base + " --total-steps 13107200"


def test_history_remeasures_under_the_new_files_scenario(tmp_path, monkeypatch):
    """The shipped v1 policy's scenario has no [constraints]: re-measured for the card of its successor it
    must be flown under the successor's scenario (the file being shipped, not the one still in --out)."""
    from rpod.common.paths import DEFAULT_POLICY
    from rpod.train import model_card

    hist = DEFAULT_POLICY.parent / "history"
    tags = json.loads((hist / "index.json").read_text())
    out = tmp_path / "model"
    (out / "history" / tags[0]).mkdir(parents=True)
    for name in ("policy.pt", "results.json"):
        shutil.copyfile(hist / tags[0] / name, out / "history" / tags[0] / name)
    (out / "history" / "index.json").write_text(json.dumps(tags[:1]))
    shutil.copyfile(hist / tags[0] / "policy.pt", out / "policy.pt")  # --out still holds the old policy
    monkeypatch.setattr(model_card, "REMEASURE", ("test", 2, 7))
    [h] = model_card.collect_history(out, DEFAULT_POLICY)
    assert "constraints" in h["remeasured"]["policy"]
    assert h["remeasured"]["policy"]["constraints"]["fov"]["runs_active"] == 2
