"""Smoke test of the main job at a tiny budget: pretrain -> finetune -> evaluate, as a user runs them (subprocesses;
a baseline's training and the diagnosis run in this process), on a tiny synthetic split in a temporary folder.
Checks that the checkpoints, a NAVSIM CSV per method and the table are produced (PDMS and, with --metric both,
EPDMS), that the checkpoint alone rebuilds the model, and that every score is finite."""
import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
import data  # noqa: E402
import evaluate  # noqa: E402
import pretrain  # noqa: E402
from common import load_checkpoint  # noqa: E402

TINY_DATA = ["--data.n_train", "16", "--data.n_val", "4", "--data.n_test", "4", "--data.anchor_sizes", "64"]
TINY_MODEL = ["--model.n_anchors", "64", "--model.d_model", "32", "--model.n_heads", "2", "--model.n_layers", "1",
              "--model.d_ffn", "64", "--model.cnn_channels", "8", "16", "16", "32"]


def run(*args):
    proc = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{' '.join(args)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


def test_pretrain_finetune_evaluate(tmp_path, capsys):
    ck, res, root = tmp_path / "checkpoints", tmp_path / "results", tmp_path / "data"
    common = ["--data.root", str(root), "--epochs", "1", "--batch_size", "8", "--workers", "1", "--device", "cpu"]
    out1 = run("pretrain.py", *common, *TINY_DATA, *TINY_MODEL, "--out", str(ck / "pretrain.pt"),
               "--run_dir", str(tmp_path / "runs" / "pretrain"))
    assert "val PDMS" in out1
    run("finetune.py", "--init", str(ck / "pretrain.pt"), "--out", str(ck / "finetune.pt"), "--epochs", "1",
        "--batch_size", "8", "--workers", "1", "--device", "cpu", "--run_dir", str(tmp_path / "runs" / "finetune"))
    pretrain.main([*common, *TINY_DATA, "--variant", "ego_mlp", "--out", str(ck / "ego_mlp.pt"),
                   "--run_dir", str(tmp_path / "runs" / "ego_mlp")])                # a baseline row, in this process
    out3 = run("evaluate.py", "--ckpt_dir", str(ck), "--out_dir", str(res), "--workers", "1", "--latency_repeats",
               "2", "--device", "cpu", "--metric", "both")

    # checkpoints: resolved config, anchors, RNG states, history; the file alone rebuilds the model
    for name, stage in (("pretrain.pt", "pretrain"), ("finetune.pt", "finetune")):
        net, ckpt = load_checkpoint(ck / name)
        assert ckpt["stage"] == stage and ckpt["epoch"] == 1
        assert ckpt["anchors"].shape == (64, 8, 3) and {"python", "numpy", "torch"} <= set(ckpt["rng"])
        assert ckpt["config"]["data"]["root"] == str(root)
        assert all(math.isfinite(v) for row in ckpt["history"] for v in row.values() if isinstance(v, float))
        assert torch.isfinite(net.V).all()
    assert (tmp_path / "runs" / "pretrain" / "config.json").is_file()
    assert (tmp_path / "runs" / "finetune" / "log.csv").is_file()
    ft = torch.load(ck / "finetune.pt", weights_only=False)["history"]
    assert {"L_KTO", "z0", "n_pos", "n_neg", "val_PDMS"} <= set(ft[-1])

    # one NAVSIM CSV per method that ran; the average row is finite and in [0, 1]
    for method in ("human", "pdm_closed", "constant_velocity", "ego_status_mlp", "emplan_wo_ft_paper_recipe",
                   "emplan_paper_recipe"):
        rows = list(csv.reader(open(res / "csv" / f"{method}.csv")))
        assert rows[0][1:] == ["token", "valid", "no_at_fault_collisions", "drivable_area_compliance",
                               "ego_progress", "time_to_collision_within_bound", "comfort",
                               "driving_direction_compliance", "score"]
        assert len(rows) == 1 + 4 + 1 and rows[-1][1] == "average"
        assert 0.0 <= float(rows[-1][-1]) <= 1.0
    # the table: every present method has six finite numbers; missing ones are named with their command
    table = (res / "table1.md").read_text()
    assert table.splitlines()[2] in out3  # the printed table is the saved one
    for method in ("Human", "PDM-Closed", "Constant Velocity", "Ego-status MLP", "EMPlan w/o FT (paper recipe)",
                   "EMPlan (paper recipe)"):
        line = next(l for l in table.splitlines() if l.startswith(f"| {method} |"))
        nums = [float(x) for x in line.strip("|").split("|")[-6:]]
        assert all(math.isfinite(x) and 0 <= x <= 100 for x in nums), line
    assert "missing TransFuser-like" in table and "--variant single" in table
    # Table II: the anchor-based planners there are, with their PDMS and latency (no Hydra-MDP-like run here)
    table2 = (res / "table2.md").read_text().splitlines()
    assert table2[0].startswith("Table II") and [line.split(" | ")[0] for line in table2[4:]] == \
        ["| EMPlan (paper recipe)"] and table2[4].endswith(" ms |")
    assert "missing EMPlan (--recipe ours)" in table and "python finetune.py --recipe ours" in table
    # --metric both: Table I in EPDMS beside it, NAVSIM v2's CSV columns per method, EC from the previous frames
    for method in ("human", "pdm_closed", "constant_velocity", "ego_status_mlp", "emplan_wo_ft_paper_recipe",
                   "emplan_paper_recipe"):
        rows = list(csv.reader(open(res / "csv_v2" / f"{method}.csv")))
        assert rows[0][1:] == ["token", "valid", "no_at_fault_collisions", "drivable_area_compliance",
                               "driving_direction_compliance", "traffic_light_compliance", "ego_progress",
                               "time_to_collision_within_bound", "lane_keeping", "history_comfort",
                               "two_frame_extended_comfort", "score"]
        assert len(rows) == 1 + 4 + 1 and rows[-1][1] == "average_all_frames"
        assert all(math.isfinite(float(x)) and 0 <= float(x) <= 1 for r in rows[1:] for x in r[3:]), method
    table_v2 = (res / "table1_epdms.md").read_text()
    assert table_v2.splitlines()[2] in out3 and table.splitlines()[2] in out3   # both printed
    for method in ("Human", "PDM-Closed", "Constant Velocity", "Ego-status MLP", "EMPlan w/o FT (paper recipe)",
                   "EMPlan (paper recipe)"):
        line = next(l for l in table_v2.splitlines() if l.startswith(f"| {method} |"))
        nums = [float(x) for x in line.strip("|").split("|")[-10:]]
        assert all(math.isfinite(x) and 0 <= x <= 100 for x in nums), line
    for fig in ("fig3_qualitative.png", "fig5_rewards.png", "training_curves.png", "claims.png"):
        assert (res / "figures" / fig).stat().st_size > 10_000
    # the diagnosis of both EMPlan checkpoints: every section, the selection rows within [0, 100], the oracle on top
    capsys.readouterr()
    evaluate.main(["--ckpt_dir", str(ck), "--out_dir", str(res), "--workers", "1", "--device", "cpu", "--diagnose"])
    out4 = capsys.readouterr().out
    text = (res / "diagnosis.md").read_text()
    assert text.strip() in out4 and text.count("### ") == 2
    for section in ("Selection", "Which head limits", "NC and TTC against what t = 0 shows", "Sub-score heads",
                    "Reliability", "The DAC head where the BEV ends", "Offsets"):
        assert text.count(section) == 2, section
    rows = [l.split("|") for l in text.splitlines() if l.startswith("| raw anchors |")]
    pdms = [float(r[3]) for r in rows]
    assert len(rows) == 10 and all(0 <= v <= 100 for v in pdms) and all(pdms[0] >= v for v in pdms[:5])
    # with NC and TTC true too, the forecast table's last row is the selection's "S_im + the true sub-scores"
    true_rows = [l.split("|")[2] for l in text.splitlines() if l.startswith("| the true NC and TTC |")]
    sel_rows = [l.split("|")[3] for l in text.splitlines()
                if l.startswith("| refined candidates | the model's S_im + the true sub-scores |")]
    assert len(true_rows) == 2 and true_rows == sel_rows
    # every refined candidate is within the BEV or reaches past it; the DAC failures of the picks are counted once
    extent = [l.split("|") for l in text.splitlines() if l.startswith(("| within the BEV (32 m ahead, 32 m aside) |",
                                                                         "| reaching past it |"))]
    assert len(extent) == 4
    for within, past in (extent[:2], extent[2:]):
        assert abs(float(within[2]) + float(past[2]) - 100) <= 0.11
        assert 0 <= int(within[5]) + int(past[5]) <= 4


def test_past_frame_model_is_read_only_on_data_with_past_frames(tmp_path, capsys):
    """--data.past_frame true trains on its own cache; evaluate.py scores that checkpoint there, names it as not
    readable (with the command that reads it) on a cache without past frames, and --diagnose refuses it there.
    In this process, at the smallest sizes (the subprocess path is the test above)."""
    ck, past, plain = tmp_path / "checkpoints", tmp_path / "past", tmp_path / "plain"
    small = ["--data.n_train", "8", "--data.n_val", "2", "--data.n_test", "2", "--data.anchor_sizes", "32"]
    model = [*TINY_MODEL, "--model.n_anchors", "32"]                          # the last value given wins
    pretrain.main(["--data.root", str(past), "--data.past_frame", "true", "--epochs", "1", "--batch_size", "8",
                   "--workers", "1", "--device", "cpu", *small, *model, "--out", str(ck / "pretrain.pt"),
                   "--run_dir", str(tmp_path / "runs")])
    data.main(["--data.root", str(plain), "--data.workers", "1", "--n_anchors", "32", *small])
    common = ["--ckpt_dir", str(ck), "--workers", "1", "--latency_repeats", "1", "--device", "cpu", "--figures",
              "false"]
    evaluate.main([*common, "--out_dir", str(tmp_path / "res_past")])
    assert (tmp_path / "res_past" / "csv" / "emplan_wo_ft_paper_recipe.csv").is_file()
    capsys.readouterr()
    evaluate.main([*common, "--out_dir", str(tmp_path / "res_plain"), "--data_root", str(plain)])
    out = capsys.readouterr().out
    assert not (tmp_path / "res_plain" / "csv" / "emplan_wo_ft_paper_recipe.csv").exists()
    assert f"reads the frame 0.5 s earlier, which {plain} lacks (read it with `python evaluate.py --data_root " \
           f"{past}`)" in out
    with pytest.raises(SystemExit, match=f"pass --data_root {past}"):
        evaluate.main([*common, "--out_dir", str(tmp_path / "res_d"), "--diagnose", "--data_root", str(plain)])
