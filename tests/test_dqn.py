"""DeepPro's DQN (Alg. 2): it learns a trivially learnable case, checkpoints round-trip exactly, a mismatched or
damaged checkpoint fails on one line (exit 2), training is reproducible, and the shipped policies are picked by
trajectory."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from gsrc_mav.cli.main import main
from gsrc_mav.model.draws import stream_key
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.model.trajectories import build_trajectory
from gsrc_mav.rl import checkpoint as checkpoint_module
from gsrc_mav.rl.checkpoint import (
    CHECKPOINT_DIR,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    shipped_checkpoint,
)
from gsrc_mav.rl.config import DqnConfig
from gsrc_mav.rl.dqn import train
from gsrc_mav.rl.env import ObservationSpec, action_branches, action_table
from gsrc_mav.rl.policy import DqnGenerator, generator_from_result
from gsrc_mav.sim.simulator import run_episode

from .conftest import PERFECT

# Small sizes so each training takes a second or two; these are test sizes, not the defaults.
FAST = dict(hidden=(32,), learning_starts=200, exploration_fraction=0.3, learning_rate=1e-3, target_every=1,
            batch_size=32)


def greedy_mse(result, sc, seed=0, q_network=None):
    """One greedy episode of a trained result (or of ``q_network`` with the scenario's paper-state encoding)."""
    target = build_trajectory(sc)
    if q_network is None:
        generator = generator_from_result(result, sc, target)
    else:
        generator = DqnGenerator(q_network, ObservationSpec.from_scenario(sc, "paper"), action_table(sc), target)
    return run_episode(sc, sc.scheme("deeppro"), stream_key(seed), generator, target).mse


def test_paper_state_learns_a_constant_velocity_target_on_a_perfect_channel_to_zero_error():
    # With V^X = {0, 3000}, V^Y = {0, 2000} the UAV can never get ahead of the line g_i = p_0 + i T (3000, 2000, 0),
    # so A = (3000, 2000, 0) is optimal in every state and its greedy episode has MSE 0 exactly (perfect channel:
    # every command arrives after ~1e-15 s). Any other action at one TTI leaves an error of >= 2 m for good.
    # Training stops at the first greedy episode with MSE 0 (scored every 2 episodes once learning has started);
    # over seeds 0..15 this took 4-34 of the 40 episodes allowed (seed 0: 6), about a second.
    sc = load_scenario("paper", PERFECT + ["actions.vx=[0,3000]", "actions.vy=[0,2000]"])
    cfg = DqnConfig(episodes=40, **dict(FAST, exploration_fraction=0.1))
    scores = []

    def learned(log, q_network):
        if log.episode % 2 or log.episode * sc.timing.n_tti <= cfg.learning_starts:
            return False
        scores.append(greedy_mse(None, sc, q_network=q_network))
        return scores[-1] < 1e-6

    result = train(sc, "deeppro", cfg, seed=0, stop=learned)
    assert result.history[0].mse > 100            # the first episodes explore (epsilon ~ 1)
    assert scores and scores[-1] < 1e-6 and len(result.history) < 40   # learned within the budget, after learning
    assert greedy_mse(result, sc) < 1e-6                                 # started; the returned network flies it


def test_relative_state_learns_the_full_121_action_line_on_a_perfect_channel():
    # The relative state carries g_i - p_{i-1}; the best action is the velocity nearest (g_i - p_{i-1}) / T. An
    # untrained uniform policy scores thousands of m^2 here; "near zero" is below 2 m^2 (one wrong action of the
    # 1000 m/s grid costs >= 1 m of error for the rest of the episode). Over seeds 0..7 the final greedy MSE was
    # 0-0.72 m^2 after these 60 episodes (about 6 s).
    sc = load_scenario("paper", PERFECT)
    result = train(sc, "deeppro", DqnConfig(episodes=60, observation="relative",
                                            **dict(FAST, hidden=(64,), exploration_fraction=0.2)), seed=1)
    assert result.history[0].mse > 1000
    assert greedy_mse(result, sc) < 2.0


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 3-episode training of the paper scenario, saved; enough for format tests."""
    sc = load_scenario("paper")
    result = train(sc, "deeppro", DqnConfig(episodes=3, **FAST), seed=5)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, result, sc, "deeppro", 5, "test")
    return sc, result, path


def test_checkpoint_round_trip_gives_identical_q_values_and_actions(tiny):
    sc, result, path = tiny
    loaded = load_checkpoint(path, sc)
    obs = torch.from_numpy(np.random.default_rng(0).normal(size=(500, 4)).astype(np.float32))
    with torch.no_grad():
        a, b = result.q_network(obs), loaded.q_network(obs)
    assert torch.equal(a, b)
    assert torch.equal(a.argmax(1), b.argmax(1))
    assert loaded.obs_spec == result.obs_spec
    assert loaded.meta["hyperparameters"]["episodes"] == 3 and loaded.meta["n_actions"] == 121


def test_same_seed_trains_the_same_weights_and_history_and_another_seed_does_not():
    sc = load_scenario("paper")
    cfg = DqnConfig(episodes=3, **FAST)
    a, b, c = train(sc, "gsrc", cfg, seed=3), train(sc, "gsrc", cfg, seed=3), train(sc, "gsrc", cfg, seed=4)
    sa, sb, sc_ = a.q_network.state_dict(), b.q_network.state_dict(), c.q_network.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert [(h.mse, h.epsilon, h.loss) for h in a.history] == [(h.mse, h.epsilon, h.loss) for h in b.history]
    assert not all(torch.equal(sa[k], sc_[k]) for k in sa)
    assert [h.mse for h in a.history] != [h.mse for h in c.history]


def one_line_error(capsys, *argv):
    assert main(list(argv)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def test_mismatched_action_space_is_a_one_line_error(tiny, capsys):
    _, _, path = tiny
    err = one_line_error(capsys, "simulate", "--scheme", "deeppro", "--runs", "1", "--checkpoint", str(path),
                         "--set", "actions.vx=[-1000,0,1000]")
    assert "different action space (121 actions" in err and "33 actions" in err


def test_mismatched_scenario_names_the_field_and_the_override_flag(tiny, capsys):
    _, _, path = tiny
    err = one_line_error(capsys, "simulate", "--scheme", "deeppro", "--runs", "1", "--checkpoint", str(path),
                         "--set", "channel.power_dbm=20")
    assert "another scenario" in err and "channel.power_dbm: 18.0 -> 20.0" in err
    assert "--allow-scenario-mismatch" in err
    # ... which, given, runs it anyway (same action space).
    assert main(["simulate", "--scheme", "deeppro", "--runs", "1", "--checkpoint", str(path), "--set",
                 "channel.power_dbm=20", "--allow-scenario-mismatch", "--json"]) == 0


def test_checkpoint_of_another_queue_is_a_one_line_error(capsys):
    err = one_line_error(capsys, "simulate", "--scheme", "deeppro", "--runs", "1", "--checkpoint",
                         str(CHECKPOINT_DIR / "gsrc-line.pt"))
    assert "'queue': 'vaqom'} but runs on" in err and "'queue': 'latest'}" in err


def test_damaged_checkpoints_are_one_line_errors(tiny, tmp_path, capsys):
    _, _, good = tiny
    cases = {}
    # Truncated weights.
    (tmp_path / "cut.pt").write_bytes(good.read_bytes()[:1000])
    (tmp_path / "cut.json").write_text(good.with_suffix(".json").read_text())
    cases["cut.pt"] = "no usable weights"
    # Garbage description.
    (tmp_path / "junk.pt").write_bytes(good.read_bytes())
    (tmp_path / "junk.json").write_text("{not json")
    cases["junk.pt"] = "not a gsrc-mav-dqn/1 checkpoint description"
    # Weights without their JSON.
    (tmp_path / "lone.pt").write_bytes(good.read_bytes())
    cases["lone.pt"] = "is missing"
    # Weights of another network shape under a valid description.
    meta = json.loads(good.with_suffix(".json").read_text())
    meta["hyperparameters"]["hidden"] = [16, 16]
    (tmp_path / "shape.pt").write_bytes(good.read_bytes())
    (tmp_path / "shape.json").write_text(json.dumps(meta))
    cases["shape.pt"] = "no usable weights for a 4-input network of hidden sizes [16, 16]"
    cases["absent.pt"] = "no such file"
    for name, message in cases.items():
        err = one_line_error(capsys, "simulate", "--scheme", "deeppro", "--runs", "1", "--checkpoint",
                             str(tmp_path / name))
        assert message in err, (name, err)


def test_damaged_checkpoint_from_a_real_process_exits_2_without_traceback(tmp_path):
    (tmp_path / "x.pt").write_bytes(b"\x00" * 64)
    (tmp_path / "x.json").write_text("[]")
    p = subprocess.run([sys.executable, "-m", "gsrc_mav", "simulate", "--scheme", "gsrc", "--runs", "1",
                        "--checkpoint", str(tmp_path / "x.pt")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr and p.stderr.count("\n") == 1


@pytest.mark.parametrize("scheme", ["deeppro", "gsrc"])
def test_shipped_checkpoint_follows_the_trajectory(scheme, tmp_path, monkeypatch):
    line = load_scenario("paper")
    rand = load_scenario("paper", ["trajectory.kind=random"])
    plan = load_scenario("paper", ["trajectory.kind=plan", "trajectory.file=examples/square.plan"])
    other_seed = load_scenario("paper", ["trajectory.kind=random", "trajectory.seed=123"])
    assert shipped_checkpoint(line, line.scheme(scheme)).name == f"{scheme}-line.pt"
    assert shipped_checkpoint(rand, rand.scheme(scheme)).name == f"{scheme}-random.pt"
    # A trajectory no paper-state policy was trained on falls to the shipped relative-state policy ...
    for sc in (plan, other_seed):
        assert shipped_checkpoint(sc, sc.scheme(scheme)).name == f"{scheme}-relative.pt"
    # ... and without one (a directory of the paper-state policies only) it is the clear error, not a wrong policy.
    only = tmp_path / "paper-state"
    only.mkdir()
    for kind in ("line", "random"):
        for ext in (".pt", ".json"):
            shutil.copy(CHECKPOINT_DIR / f"{scheme}-{kind}{ext}", only)
    monkeypatch.setattr(checkpoint_module, "CHECKPOINT_DIR", only)
    assert shipped_checkpoint(rand, rand.scheme(scheme)).name == f"{scheme}-random.pt"
    # (no policy for a plan at all; the random-trajectory policy was trained on another trajectory seed)
    with pytest.raises(CheckpointError, match=f"no shipped checkpoint for {scheme} on trajectory 'plan'"):
        shipped_checkpoint(plan, plan.scheme(scheme))
    with pytest.raises(CheckpointError, match="another scenario"):
        shipped_checkpoint(other_seed, other_seed.scheme(scheme))
    monkeypatch.undo()
    # Another scheme's composition is no part of a policy's scenario ...
    other = load_scenario("paper", ["schemes.feedback.link=proactive"])
    assert shipped_checkpoint(other, other.scheme(scheme)).name == f"{scheme}-line.pt"
    # ... but a changed channel matches no shipped policy: the clear error, not a silent use.
    ch = load_scenario("paper", ["channel.power_dbm=20"])
    with pytest.raises(CheckpointError, match="another scenario"):
        shipped_checkpoint(ch, ch.scheme(scheme))


def test_shipped_checkpoints_load_with_their_trainer_and_backend_record():
    # Written before the trainer field and the list of backends: the paper-state policies by Alg. 2's reference
    # loop (num_envs 1, autograd), the paper-fit ones by the vectorised trainer, compiled throughout (the one backend
    # their JSON names, which "auto" never left once it ran compiled).
    line = load_checkpoint(CHECKPOINT_DIR / "deeppro-line.pt", load_scenario("paper"))
    assert line.config.trainer == "reference" and line.step_backends == [{"backend": "autograd", "from_step": 0}]
    fit = load_checkpoint(CHECKPOINT_DIR / "paper-fit-deeppro-line.pt", load_scenario("paper-fit"))
    assert (fit.config.trainer, fit.config.num_envs) == ("vectorised", 32)
    assert fit.step_backends == [{"backend": "compiled", "from_step": 0}]


def test_every_shipped_checkpoint_records_the_command_that_made_it_and_is_small():
    shipped = sorted(CHECKPOINT_DIR.glob("*.pt"))
    assert shipped
    for pt in shipped:
        meta = json.loads(pt.with_suffix(".json").read_text())
        assert meta["command"].startswith("gsrc-mav train ") and f"--out gsrc_mav/checkpoints/{pt.name}" in \
            meta["command"], pt.name
        assert f"--scheme {meta['scheme']}" in meta["command"]
        assert pt.stat().st_size < 300_000


def untrained_mse(sc, cfg: DqnConfig, seed: int, runs: int = 2) -> float:
    """The greedy MSE, on the bench's scoring draws, of the network a training of ``seed`` starts from: what a trainer
    whose updates did nothing would score at every scoring."""
    from gsrc_mav.benchmarks.train import Scorer
    from gsrc_mav.rl.dqn import init_networks

    obs_spec = ObservationSpec.from_scenario(sc, cfg.observation)
    q, _ = init_networks(obs_spec.dim, len(action_table(sc)), cfg, np.random.default_rng(seed), action_branches(sc))
    return Scorer(sc, "deeppro", runs, cfg.observation)(q)


def test_bench_train_reports_rates_and_time_to_target(capsys):
    # The task of test_paper_state_learns_a_constant_velocity_target...: V^X = {0, 3000}, V^Y = {0, 2000} on a perfect
    # channel, where only the line's own velocity at every TTI flies it with MSE 0 exactly; the target is that
    # zero (1e-6 m^2). The untrained network of seed 1 scores tens of thousands of m^2 (asserted below), so a trainer
    # that learned nothing misses it; no gradient step is taken before transition 1001 (learning_starts), so the
    # greedy policy cannot change before episode 11. Measured: both trainers reach it at episode 12-13.
    from gsrc_mav.rl.config import vectorised

    line4 = PERFECT + ["actions.vx=[0,3000]", "actions.vy=[0,2000]"]
    sets = [a for o in line4 for a in ("--set", o)]
    assert main(["bench", "train", *sets, "--episodes", "24", "--seeds", "1", "--env-episodes", "2", "--eval-runs",
                 "2", "--eval-every", "1", "--num-envs", "2", "--target-mse", "1e-6", "--trainers",
                 "scalar,vectorised", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    sc = load_scenario("paper", line4)
    assert untrained_mse(sc, DqnConfig(), 1) > 1000 and untrained_mse(sc, vectorised(24, 2), 1) > 1000
    for name in ("scalar", "vectorised"):
        assert out[name]["reached"] == "1/1", name
        run = out[name]["runs"][0]
        assert run["reached"]["mse"] <= 1e-6 and 11 <= run["reached"]["episode"] < 24, (name, run)
        assert run["steps"] == run["episodes"] * 99 and run["episodes"] == run["reached"]["episode"]
    assert [b["backend"] for b in out["scalar"]["runs"][0]["step_backends"]] == ["autograd"]
    assert out["env_steps_per_s"]["scalar"] > 0 and out["env_steps_per_s"]["vectorised"] > 0
    assert out["hyperparameters"]["vectorised"]["num_envs"] == 2 and out["ratio"]["scalar"]["time_to_target"] > 0
    assert "sb3" not in out


def test_bench_train_stacked_trains_its_seeds_in_one_program(capsys):
    # --stack 3: seeds 1..3 in one program, one entry each, on the default preset (relative-last) over all 121
    # actions of a perfect channel. The target, 10 m^2, is below what the untrained networks of seeds 1..3 score
    # (asserted: the lowest is ~200 m^2), so each seed meets it only by learning; measured with the joint head, seed
    # 1 reached 1.3 m^2 after 96 episodes, seed 2 4.9 after 64 and seed 3 0.0 after 32 (rounds of 32). The stacked
    # trainer's seed 1 is the robust trainer's seed 1 trained alone: the same episode and MSE.
    sets = [a for o in PERFECT for a in ("--set", o)]
    assert main(["bench", "train", *sets, "--episodes", "128", "--seeds", "1", "--env-episodes", "2", "--eval-runs",
                 "2", "--eval-every", "32", "--target-mse", "10", "--trainers", "robust,stacked,stacked-eager",
                 "--stack", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    from gsrc_mav.rl.config import DEFAULT_PRESET, preset

    sc = load_scenario("paper", PERFECT)
    assert min(untrained_mse(sc, preset(DEFAULT_PRESET, 128), seed) for seed in (1, 2, 3)) > 100
    assert out["hyperparameters"]["robust"]["observation"] == "relative-last"
    for name in ("stacked", "stacked-eager"):
        runs = out[name]["runs"]
        assert out[name]["reached"] == "3/3" and all(r["reached"]["mse"] <= 10 for r in runs), name
        assert all(r["reached"]["episode"] % 32 == 0 and r["steps"] == r["episodes"] * 99 for r in runs)
    robust = out["robust"]["runs"][0]
    assert out["robust"]["reached"] == "1/1"
    # (the stacked trainer goes on until every seed has reached it: seed 1's reached entry is its lone training's)
    assert out["stacked"]["runs"][0]["reached"]["episode"] == robust["reached"]["episode"]
    assert out["stacked"]["runs"][0]["reached"]["mse"] == robust["reached"]["mse"]
    # stacked-eager runs the eager step whatever GSRC_MAV_STEP says (the suite's is eager too: both are here)
    assert out["stacked-eager"]["runs"][0]["step_backends"] == [{"backend": "eager", "from_step": 0}]
    assert os.environ["GSRC_MAV_STEP"] == "eager"


def test_bench_train_measures_sb3_beside_ours(capsys):
    # Stable-Baselines3 is the `bench` extra, which `make test` installs: its DQN trains on our env, scored like ours,
    # on the task of test_bench_train_reports_rates_and_time_to_target (the target: MSE 0, 1e-6 m^2). Scored after
    # every episode, and SB3 takes no gradient step before transition 1001 (learning_starts), so its network of
    # episodes 1-10 is its untrained one: reaching the target at episode 11 or later means that network missed it
    # ten times and the learned one met it. Measured: seed 1 at episode 16. (SB3's untrained networks of seeds 2
    # and 3 already fly this 4-action line exactly: they meet the target at episode 1, so they would test nothing.)
    pytest.importorskip("stable_baselines3", reason="the bench extra (pip install -e .[bench])")
    line4 = PERFECT + ["actions.vx=[0,3000]", "actions.vy=[0,2000]"]
    assert main(["bench", "train", *[a for o in line4 for a in ("--set", o)], "--episodes", "30", "--seeds", "1",
                 "--env-episodes", "2", "--eval-runs", "2", "--eval-every", "1", "--num-envs", "2", "--target-mse",
                 "1e-6", "--trainers", "vectorised,sb3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    run = out["sb3"]["runs"][0]
    assert out["sb3"]["reached"] == "1/1" and run["reached"]["mse"] <= 1e-6
    assert 11 <= run["reached"]["episode"] == run["episodes"] < 30 and run["steps"] == run["episodes"] * 99
    assert out["ratio"]["sb3"]["steps_per_s"] > 0


def test_train_cli_writes_a_checkpoint_that_simulate_runs(tmp_path, capsys):
    out = tmp_path / "mine.pt"
    assert main(["train", "--scheme", "gsrc", "--episodes", "2", "--seed", "9", "--hidden", "8", "--eval-runs", "2",
                 "--set", "link.k_max=2", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    meta = json.loads(out.with_suffix(".json").read_text())
    assert summary["checkpoint"] == str(out) and meta["eval"]["runs"] == 2
    assert meta["hyperparameters"]["hidden"] == [8] and meta["scheme_spec"]["queue"] == "vaqom"
    assert meta["command"] == (f"gsrc-mav train --scenario paper --scheme gsrc --preset robust-long-relative-last "
                               f"--episodes 2 --seed 9 --set link.k_max=2 --hidden 8 --out {out}")
    # simulate flies the checkpoint train wrote: on train's evaluation draws (seed 10 000 + 9) it scores what train's
    # own evaluation scored, and link.k_max=2 reaches it: GSRC sends every command 1 < n <= 2 times, where k_max = 4
    # sends more than 2 on average (measured: 3.9; a lost override would show).
    def simulated(*extra):
        assert main(["simulate", "--scheme", "gsrc", "--runs", "2", "--seed", "10009", "--checkpoint", str(out),
                     "--json", *extra]) == 0
        return json.loads(capsys.readouterr().out)["results"]["gsrc"]

    two = simulated("--set", "link.k_max=2")
    assert two["mse_mean"] == pytest.approx(meta["eval"]["mse_mean"], rel=1e-9)
    assert 1.0 < two["avg_transmissions"] <= 2.0
    assert simulated("--set", "link.k_max=4", "--allow-scenario-mismatch")["avg_transmissions"] > 2.0
    err = one_line_error(capsys, "train", "--scheme", "tucf", "--episodes", "1", "--out", str(tmp_path / "t.pt"))
    assert "train needs a dqn scheme" in err


def test_bench_train_says_sb3_is_not_installed_when_it_is_not(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # import fails as if absent
    assert main(["bench", "train", "--episodes", "2", "--seeds", "1", "--env-episodes", "1", "--eval-runs", "2",
                 "--trainers", "scalar,sb3"]) == 0
    assert "sb3: not installed (pip install -e .[bench])" in capsys.readouterr().out
