"""research/ablation.sh: the study's ablation workflow (train a variant, drive it, compare it)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "research" / "ablation.sh"
CONDITIONS = ["clean", "push", "heldout", "heldout-push", "intersection", "traffic"]


def ablation(*args: str, env_extra: dict | None = None) -> subprocess.CompletedProcess:
    env = {"PATH": "/usr/bin:/bin", "WMGEN": f"{sys.executable} -m wmgen.cli", **(env_extra or {})}
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=300, check=False)


def table_rows(stdout: str) -> dict[str, list[str]]:
    rows = {}
    for line in stdout.splitlines()[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def test_compare_pairs_the_committed_rows_per_condition():
    # the RGB x30 pair (BC and world model), committed under research/results/ablations
    proc = ablation("compare", "recon-rgb30-bc", "recon-rgb30-wm")
    assert proc.returncode == 0, proc.stderr
    rows = table_rows(proc.stdout)
    assert list(rows) == CONDITIONS
    score_bc, score_wm, diff, recovery = rows["push"]
    assert score_bc.startswith("47.8") and score_wm.startswith("51.5")
    assert diff.startswith("+3.7 [+0.3, +7.8]") and "of 24" in diff
    assert recovery.startswith("+16.7")
    assert rows["clean"][3] == "–"  # no pushes, no recovery
    assert rows["traffic"][0] == "not evaluated"  # the pair predates the held-out traffic


def test_compare_reads_the_shipped_study_rows_and_pools_seeds():
    single = table_rows(ablation("compare", "wm", "bc-seed1").stdout)
    pooled = ablation("compare", "wm", "bc-seed1+bc-seed1")
    assert pooled.returncode == 0, pooled.stderr
    # pooling a row with itself averages each drive with itself: the same numbers
    assert table_rows(pooled.stdout)["push"][2] == single["push"][2]
    assert single["intersection"][0] == "not evaluated"  # bc-seed1 never drove the intersection


def test_compare_reads_the_shipped_grid_pair_rows():
    proc = ablation("compare", "grid-bc", "grid-wm")
    assert proc.returncode == 0, proc.stderr
    rows = table_rows(proc.stdout)
    # the grid pair was driven clean, pushed and on the held-out traffic only
    assert rows["clean"][0].startswith("78.8") and rows["clean"][1].startswith("80.8")
    assert rows["traffic"][2].startswith("+6.4") and "of 12" in rows["traffic"][2]
    assert rows["heldout"][0] == "not evaluated"
    seed = subprocess.run([sys.executable, str(ROOT / "research" / "seed_level.py"), "grid-bc", "grid-wm",
                           "--conditions", "traffic"], capture_output=True, text=True, cwd=ROOT, timeout=60,
                          check=False)
    assert seed.returncode == 0, seed.stderr
    cells = [c.strip() for c in seed.stdout.splitlines()[2].split("|")[1:-1]]
    assert cells[0] == "traffic" and cells[2].startswith("29.9") and cells[3].startswith("36.3")


def test_eval_conditions_can_be_narrowed_and_are_checked():
    proc = ablation("eval", "no/such/checkpoint", "x", env_extra={"CONDITIONS": "clean rain"})
    assert proc.returncode == 2
    assert "CONDITIONS holds 'rain'" in proc.stderr and "heldout-push" in proc.stderr


def test_compare_names_the_missing_results_file_and_the_fix():
    proc = ablation("compare", "wm", "no-such-run")
    assert proc.returncode != 0
    assert "research/results/ablations/no-such-run-clean.json" in proc.stderr
    assert "ablation.sh eval CHECKPOINT no-such-run" in proc.stderr


@pytest.mark.parametrize("args, message", [
    (["train", "dqn", "x"], "mode must be wm, bc, grid-wm or grid-bc"),
    (["eval", "no/such/checkpoint", "x"], "no/such/checkpoint is not a checkpoint"),
])
def test_bad_arguments_get_a_clear_error(args, message):
    proc = ablation(*args)
    assert proc.returncode != 0 and message in proc.stderr


def test_train_without_the_dataset_says_how_to_get_it(tmp_path):
    proc = ablation("train", "wm", "x", env_extra={"DATA": str(tmp_path / "missing")})
    assert proc.returncode != 0
    assert "no dataset" in proc.stderr and "checkpoints/README.md" in proc.stderr
    assert not (ROOT / "runs" / "ablations" / "x").exists()


def _script(name: str):
    """A script of research/ (not a package) as a module."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(name, ROOT / "research" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_seed_level_permutation_p_counts_every_relabelling():
    seed_level = _script("seed_level")
    # 3 against 3 fully separated: only the observed split and its mirror are as extreme, 2 of 20
    assert seed_level.permutation_p([0.1, 0.2, 0.3], [0.7, 0.8, 0.9]) == pytest.approx(0.1)
    assert seed_level.permutation_p([0.5, 0.5], [0.5, 0.5]) == 1.0  # identical groups: every split ties
    # 2 against 2: 6 splits, {0,1} and {2,3} as extreme as observed
    assert seed_level.permutation_p([0.0, 0.1], [1.0, 1.1]) == pytest.approx(2 / 6)


def test_seed_level_table_reads_the_committed_rows():
    proc = subprocess.run([sys.executable, str(ROOT / "research" / "seed_level.py"), "recon-rgb30-bc",
                           "recon-rgb30-wm", "--conditions", "push,intersection"],
                          capture_output=True, text=True, cwd=ROOT, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    rows = [line.split("|")[1:-1] for line in proc.stdout.splitlines()[2:]]
    push_score = [c.strip() for c in rows[0]]
    assert push_score[:2] == ["push", "driving score"]
    assert push_score[2].startswith("47.8") and push_score[3].startswith("51.5")
    assert push_score[4] == "+3.7" and push_score[5] == "1.00"  # one seed each: no test possible
    assert rows[1][1].strip() == "recovered %"
    bad = subprocess.run([sys.executable, str(ROOT / "research" / "seed_level.py"), "a", "b",
                          "--conditions", "rain"], capture_output=True, text=True, timeout=60, check=False)
    assert bad.returncode == 2 and "unknown condition 'rain'" in bad.stderr


def test_factor_table_averages_seeds_and_lists_missing_rows(tmp_path, monkeypatch):
    factor_table = _script("factor_table")
    monkeypatch.setattr(factor_table, "FACTORS", (
        ("reference", "shipped WM", factor_table.SHIPPED_WM),
        ("switching probability", "p = 0.5", "wm-switch0.5+wm-switch0.5-seed1+wm-switch0.5-seed2"),
        ("horizon", "a run not driven yet", "no-such-row"),
    ))
    out = tmp_path / "factors.md"
    assert factor_table.main(["--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    cells = {line.split("|")[2].strip(): [c.strip() for c in line.split("|")[3:-1]] for line in lines[2:]}
    # the shipped WM's three seeds score 71.4, 69.7, 69.6 clean (seed_level's test reads the same rows)
    assert cells["shipped WM"][:2] == ["3", "70.2"]
    assert cells["shipped WM"][2].startswith("53.9, ") and cells["shipped WM"][2].endswith(" %")
    assert cells["p = 0.5"][1] == "71.4 (+1.1)"  # 75.5, 70.2, 68.4 against the shipped seeds
    assert cells["a run not driven yet"][1:] == ["not evaluated"] * 4
    # the expert reads the state: its held-out cells repeat its training-appearance ones
    expert = cells["expert (privileged state)"]
    assert expert[1] == expert[3] and expert[2] == expert[4]
