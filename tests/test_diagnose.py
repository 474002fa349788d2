"""python -m psp.diagnose: pooled seeds worked out by hand, one-line errors for bad input, and each
subcommand on an untrained run folder (tests/evaluation/helpers.py)."""

import math

import pytest
import torch

from psp.diagnose import main
from psp.evaluation.seeds import pool_seeds
from psp.evaluation.tables import SUMMARY_COLUMNS, to_csv
from tests.evaluation.helpers import make_run


def _row(seed, safe, episodes=200, filt=1, lmbda=6.0, gs=90.0, iv=20.0):
    row = {k: "" for k in SUMMARY_COLUMNS}
    row.update(source="A+B", protocol="individual", policy="agent", role="with_filter" if filt else "without_filter",
               human="Duke", filter=filt, lmbda=lmbda if filt else math.nan, margin="true_region+0.5" if filt else "",
               seed=seed, episodes=episodes, safe_rate_pct=safe, penetration_gs_pct=gs, damage_mm=45.0,
               intervention_rate_pct=iv if filt else math.nan)
    return row


def test_pool_seeds_by_hand():
    rows = [_row(12345, 99.5, gs=92.0, iv=19.0), _row(1000, 100.0, gs=94.0, iv=21.0), _row(12345, 97.0, filt=0),
            _row(2000, 100.0, lmbda=8.0), _row(3000, 100.0, episodes=200, lmbda=8.0)]
    lam6, without, lam8 = pool_seeds(rows)
    assert lam6["seeds"] == [12345, 1000] and lam6["episodes"] == 400 and lam6["unsafe"] == 1
    assert lam6["safe_rate_pct"] == pytest.approx(99.75) and lam6["penetration_gs_pct"] == pytest.approx(93.0)
    assert lam6["intervention_pct"] == (19.0, 21.0) and math.isnan(lam6["unsafe_upper_pct"])
    assert without["filter"] is False and math.isnan(without["intervention_pct"][0]) and without["unsafe"] == 6
    assert lam8["unsafe"] == 0 and lam8["unsafe_upper_pct"] == pytest.approx(0.75)  # the rule of three: 3 / 400


def test_seeds_command(tmp_path, capsys):
    for seed, safe in ((12345, 99.5), (1000, 100.0)):
        (tmp_path / str(seed)).mkdir()
        (tmp_path / str(seed) / "results.csv").write_text(to_csv([_row(seed, safe)], SUMMARY_COLUMNS))
    assert main(["seeds", str(tmp_path)]) == 0
    line = capsys.readouterr().out.splitlines()[2]  # the files in path order: 1000, then 12345
    assert line == ("| A+B | Duke | with | 6 | true_region+0.5 | 100, 99.5 (1000, 12345) | 400 | 99.8 | – | 90.0 "
                    "| 45.0 | 20.0 |")
    with pytest.raises(SystemExit) as err:  # no episodes.csv for the per-pedicle table
        main(["seeds", str(tmp_path), "--pedicles"])
    assert err.value.code == 2 and "no episodes.csv" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["unsafe", "/no/such/run"], "no such run folder or checkpoint file"),
    (["seeds", "/no/such/folder"], "no such folder"),
    (["unsafe", ".", "--episodes", "0"], "--episodes must be >= 1"),
    (["near-wall", ".", "--margin-mode", "wide"], "invalid choice"),
    (["mirror-twin"], "required"),
])
def test_bad_input_is_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2
    out = capsys.readouterr().err.strip().splitlines()
    assert message in out[-1]


@pytest.fixture
def one_thread():
    """main() runs torch on one thread (as the diagnostics do); restored afterwards."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def test_commands_on_an_untrained_run(tmp_path, one_thread, capsys):
    run = make_run(tmp_path / "individual__Duke__0__d")
    assert main(["unsafe", str(run), "--episodes", "4", "--seed", "3", "--lmbda", "2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("individual__Duke__0__d on Duke, 4 episodes, seed 3, filter lambda 2 (")
    assert "| instance | episode | t | action |" in out and "ensemble error m - l: RMSE" in out
    assert main(["mirror-twin", str(run), "--episodes", "4", "--draws", "2"]) == 0
    assert "surface-noise draws per state" in capsys.readouterr().out
    assert main(["near-wall", str(run / "checkpoints" / "last.pt"), "--states", "20", "--batch", "20",
                 "--lmbdas", "0", "4"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("Duke: 20 poses drawn")
    assert [line.split(" | ")[2] for line in table if line.startswith("| individual")] == ["0", "4"]  # lambdas
    with pytest.raises(SystemExit) as err:
        main(["near-wall", str(run), "--pool"])
    assert err.value.code == 2 and "--pool needs at least two runs" in capsys.readouterr().err


def test_margin_oracle_on_a_config_file(tmp_path, one_thread, capsys):
    from omegaconf import OmegaConf

    from tests.evaluation.helpers import train_config

    path = tmp_path / "config.yaml"
    path.write_text(OmegaConf.to_yaml(train_config()))
    assert main(["margin-oracle", str(path), "--episodes", "4", "--sigmas", "0"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("Duke, 4 episodes, seed 4242: a reckless driller")
    rows = [line.split(" | ")[1:4] for line in lines[4:] if line.startswith("| ")]
    # the GS follower, then each rule at sigma 0 (the exact oracle: lambda 0)
    rules = ("0", "0.5", "max_step+0.5", "true_region+0.5")
    assert rows == [["-", "–", "–"]] + [[rule, "0.0", "0.0"] for rule in rules]


def test_the_oracle_ensemble_is_the_true_l_safe_plus_its_noise():
    from tensordict import TensorDict

    from psp.evaluation.oracle_margin import OracleSafety

    td = TensorDict(safe_distance=torch.tensor([[3.0], [0.0]]), batch_size=[2])
    exact = OracleSafety(0.0)(td.clone())
    assert exact["safety_mean"].tolist() == [[3.0], [0.0]] and exact["safety_std"].tolist() == [[0.0], [0.0]]
    a, b = OracleSafety(2.0, seed=5)(td.clone()), OracleSafety(2.0, seed=5)(td.clone())
    assert torch.equal(a["safety_mean"], b["safety_mean"]) and not torch.equal(a["safety_mean"], exact["safety_mean"])
    assert a["safety_std"].tolist() == [[2.0], [2.0]]
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        OracleSafety(float("nan"))
