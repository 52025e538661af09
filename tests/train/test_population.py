"""`rpod train --seeds`: a population on a local Ray Tune, each member an ordinary resumable run."""

import json
import struct

import pytest
import torch

from rpod.common.errors import InputError
from rpod.scenario.config import DEFAULT_CONFIG
from rpod.train.checkpoint import load_file
from rpod.train.population import (
    PopulationError,
    member_dir,
    parse_seeds,
    run_population,
    select_member,
    ship_source,
    start_env,
)
from rpod.train.session import run_training

TINY = f"""extends = "{DEFAULT_CONFIG}"
[time]  # short episodes: the edge-case test after each member's last update takes 20 periods, not 250
train_episode_s = 16.0
test_episode_s = 20.0
[train]
imitation_iterations = 0
num_envs = 16
rollout_steps = 8
minibatches = 2
epochs = 1
policy_hidden = [8]
value_hidden = [8]
edge_test_every = 100
edge_test_background = false
checkpoint_every = 1
threads = 1
"""
BATCH = 16 * 8


@pytest.mark.parametrize("text,seeds", [("1-5", [1, 2, 3, 4, 5]), ("4,2,9", [2, 4, 9]), ("1-3,2,7", [1, 2, 3, 7]),
                                        ("0", [0])])
def test_seed_lists(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["", "1-", "a", "5-2", "1;2"])
def test_bad_seed_lists_are_refused(text):
    with pytest.raises(InputError, match="--seeds"):
        parse_seeds(text)


def _member(seed, docks, collided=0, violated=0, score=0.0):
    return {"seed": seed, "best": {"docks": docks, "collided": collided, "violated": violated, "score": score}}


def test_selection_across_members_follows_the_trainers_rule():
    # docks first, then fewer collisions, then fewer violating runs, then the score; a tie to the lower seed
    assert select_member([_member(1, 120, score=9.0), _member(2, 128, score=-50.0)])["seed"] == 2
    assert select_member([_member(1, 128, collided=1, score=9.0), _member(2, 128, violated=5)])["seed"] == 2
    assert select_member([_member(1, 128, violated=2, score=9.0), _member(2, 128, violated=1)])["seed"] == 2
    assert select_member([_member(1, 128, score=-3.0), _member(2, 128, score=-2.0)])["seed"] == 2
    assert select_member([_member(3, 128, score=-2.0), _member(2, 128, score=-2.0)])["seed"] == 2
    with pytest.raises(PopulationError):
        select_member([])


def _weights(run):
    return load_file(run / "checkpoint.pt")["actor"]


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the population calls of this module (run_population leaves a running Ray as it is)."""
    import ray

    start_env()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_population_on_local_ray_trains_resumes_and_selects(tmp_path, local_ray):
    torch.set_num_threads(1)
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "pop"
    first = run_population(config, out, [1, 2], total_steps=2 * BATCH)
    assert [m["env_steps"] for m in first["members"]] == [2 * BATCH, 2 * BATCH]
    # a member is the run `rpod train --seed s` makes, bit for bit
    run_training(config, tmp_path / "alone-2", seed=2, total_steps=3 * BATCH, progress=False, tensorboard=False)
    # the trainer's process-wide arithmetic (denormal flushing, threads) is put back: the smallest binary32
    # denormal survives a float conversion and a product again
    assert struct.unpack("<f", struct.pack("<I", 1))[0] == 2.0**-149 and 2.0**-1070 * 0.5 != 0.0
    assert torch.get_num_threads() == 1
    # run again with a later target: both members resume, and resuming is exact
    again = run_population(config, out, [1, 2], total_steps=3 * BATCH)
    assert [m["env_steps"] for m in again["members"]] == [3 * BATCH, 3 * BATCH]
    alone, member = _weights(tmp_path / "alone-2"), _weights(member_dir(out, 2))
    assert all(torch.equal(alone[k], member[k]) for k in alone)
    assert not torch.equal(_weights(member_dir(out, 1))["mean_net.0.weight"], member["mean_net.0.weight"])
    # the choice: the rule applied to each member's best edge test, as its own checkpoint records it
    record = json.loads((out / "population.json").read_text())
    bests = {s: load_file(member_dir(out, s) / "checkpoint.pt")["train_state"]["best"] for s in (1, 2)}
    expected = select_member([{"seed": s, "best": b} for s, b in bests.items()])["seed"]
    assert record["selected_seed"] == expected
    src, pop = ship_source(out)
    assert src == member_dir(out, expected) and pop["selected_seed"] == expected
    assert ship_source(member_dir(out, 1)) == (member_dir(out, 1), None)  # a single run ships itself


@pytest.mark.parametrize("extra, message", [
    (["--seeds", "1-2", "--seed", "3"], "drop --seed and --resume"),
    (["--seeds", "1-2", "--resume"], "drop --seed and --resume"),
    (["--ray", "127.0.0.1:6379"], "--ray goes with --seeds"),
    (["--seeds", "5-2"], "the range 5-2 is empty"),
])
def test_population_options_are_checked_before_anything_runs(tmp_path, capsys, extra, message):
    from rpod.cli import main

    assert main(["train", "--out", str(tmp_path / "pop"), *extra]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "pop").exists()
