"""Run names: built by the rule files and read back by the report from one module."""

from semval.runs import base_run, gated_twin, is_repaired, repaired_run, run_sort_key, runs_grid


def test_the_grid_names_every_mapper_seed_and_gating_and_their_repaired_runs():
    grid = runs_grid({"mappers": ["incremental", "global"], "seeds": [0, 1], "gating": ["none", "semantic"],
                      "repair": True})
    assert len(grid) == 16 and grid["global-seed1-semantic"] == {"mapper": "global", "seed": 1, "gating": "semantic",
                                                                   "repaired_from": None}
    assert grid["incremental-seed0-repaired"]["repaired_from"] == "incremental-seed0"
    assert set(runs_grid({"mappers": ["global"], "seeds": [3], "gating": ["none"], "repair": False})) == {"global-seed3"}


def test_names_read_back():
    run = repaired_run("incremental-seed0")
    assert is_repaired(run) and base_run(run) == "incremental-seed0" and not is_repaired(base_run(run))
    assert gated_twin(run) == "incremental-seed0-semantic-repaired" and gated_twin("global-seed1") == "global-seed1-semantic"
    names = ["incremental-seed1", "global-seed0-repaired", "incremental-seed0-repaired", "global-seed0", "incremental-seed0"]
    assert sorted(names, key=run_sort_key) == ["global-seed0", "global-seed0-repaired", "incremental-seed0",
                                               "incremental-seed0-repaired", "incremental-seed1"]
