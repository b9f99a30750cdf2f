"""evaluate.py's statistics against independent truth: the within-scene AUC against the Mann-Whitney formula and
brute-force pair counts, the paired bootstrap CI on constructed differences, the PDMS of sub-scores against the
scorer's own aggregate, the reliability table's ECE, and which samples the real-log figures draw."""
import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import data  # noqa: E402
from analysis import diagnosis  # noqa: E402
import evaluate  # noqa: E402
from analysis import figures, tables  # noqa: E402
import scorer  # noqa: E402
import world  # noqa: E402
from golden import load_case, load_cases  # noqa: E402


def mann_whitney_auc(pred, positive):
    """ROC AUC = (rank sum of the positives - n+ (n+ + 1) / 2) / (n+ n-), average ranks for ties."""
    order = np.argsort(pred, kind="stable")
    ranks = np.empty(len(pred))
    ranks[order] = np.arange(1, len(pred) + 1)
    for v in np.unique(pred):                                                 # ties share their average rank
        ranks[pred == v] = ranks[pred == v].mean()
    n_pos, n_neg = positive.sum(), (~positive).sum()
    return (ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg)


def test_concordance_is_the_roc_auc_for_binary_targets_and_counts_pairs_otherwise():
    rng = np.random.default_rng(0)
    pred = np.round(rng.random((5, 40)), 1)                                   # rounded: many ties
    target = (rng.random((5, 40)) < 0.4).astype(float)
    auc, n = diagnosis.concordance(pred, target)
    assert n == 5 and auc == pytest.approx(np.mean([mann_whitney_auc(p, t > 0) for p, t in zip(pred, target)]))
    three = rng.choice([0.0, 0.5, 1.0], (3, 30))                              # NC's levels: brute-force pairs
    want = []
    for p, t in zip(pred[:3, :30], three):
        pairs = [(i, j) for i in range(30) for j in range(30) if t[i] > t[j]]
        want.append(np.mean([1.0 if p[i] > p[j] else 0.5 if p[i] == p[j] else 0.0 for i, j in pairs]))
    assert diagnosis.concordance(pred[:3, :30], three)[0] == pytest.approx(np.mean(want))
    assert diagnosis.concordance(-three, three)[0] == 0.0 and diagnosis.concordance(three, three)[0] == 1.0
    mask = np.zeros((3, 30), bool)                                            # no ordered pair: the scene is left out
    assert diagnosis.concordance(pred[:3, :30], three, mask) == (pytest.approx(float("nan"), nan_ok=True), 0)


def test_paired_ci_on_constructed_differences():
    rng = np.random.default_rng(1)
    b = rng.random((3, 400))
    m, lo, hi = evaluate.paired_ci(b + 0.02, b)                               # +2 points in every scene
    assert m == pytest.approx(2.0) and lo == pytest.approx(2.0) and hi == pytest.approx(2.0)
    noise = rng.normal(0, 0.1, (3, 400))
    m, lo, hi = evaluate.paired_ci(b + noise - noise.mean(), b)               # zero-mean: the CI holds 0
    assert lo < 0 < hi and abs(m) < 1e-9
    lines = evaluate.comparisons({"A": b + 0.02, "B": b, "C": b - 0.02}, [("A", "B"), ("C", "B"), ("A", "Z")])
    assert len(lines) == 2 and lines[0].endswith("A > B holds") and lines[1].endswith("C > B reversed")


def test_comparisons_collect_the_paper_claims_with_the_papers_difference(tmp_path):
    """A pair of two rows the paper reports is a claim: the paper's difference (its Table IV: 87.8 - 81.6 = +6.2)
    beside ours; a pair the paper lacks is printed but is no claim. figures.claims draws them."""
    b = np.random.default_rng(2).random((3, 400))
    per_row = {"offset on, SFLoss off": b - 0.014, "offset off, SFLoss off": b, "ours": b + 0.01}
    claims = []
    lines = evaluate.comparisons(per_row, [("offset on, SFLoss off", "offset off, SFLoss off"),
                                           ("ours", "offset off, SFLoss off")], claims=claims, table="Table IV")
    assert len(lines) == 2 and "paper +6.2; here -1.4 PDMS" in lines[0] and "paper" not in lines[1]
    assert len(claims) == 1 and claims[0][:3] == ("Table IV", "offset on, SFLoss off", "offset off, SFLoss off")
    paper, here, lo, hi = claims[0][3:]
    assert paper == pytest.approx(6.2) and here == pytest.approx(-1.4)
    assert lo == pytest.approx(-1.4) and hi == pytest.approx(-1.4)           # the same difference in every scene
    figures.claims(tmp_path / "claims.png", claims)
    assert (tmp_path / "claims.png").stat().st_size > 5_000


def test_pdms_of_subscores_is_the_scorers_aggregate():
    cache, trajs = load_case(load_cases()[3])
    r = scorer.score(cache, trajs)
    assert np.allclose(diagnosis.pdms(r.subscores())[r.valid], r.score[r.valid], atol=1e-12)


def test_calibration_table_and_ece():
    rng = np.random.default_rng(2)
    prob = rng.random(20000)
    rows, ece = diagnosis.calibration(prob, (rng.random(20000) < prob).astype(float))   # calibrated by construction
    assert ece < 0.02 and sum(n for _, _, n in rows) == 20000
    rows, ece = diagnosis.calibration(prob, np.ones(20000))                    # always 1: ECE = 1 - mean prob
    assert ece == pytest.approx(1 - prob.mean())


def test_every_ablation_row_has_a_command_that_writes_its_checkpoint():
    """Each row's command (train_command, with a seed and without) parses with its script's own CLI and writes the
    file the row reads, with the recipe its name says; a Stage II row starts from its recipe's Stage I file in the
    same folder; every compared pair names rows of its table."""
    import finetune
    import pretrain
    from config import parse_config
    for tab, spec in {**tables.ABLATIONS, "I": dict(rows=[(m[0], m[4], m[5]) for m in tables.METHODS
                                                           if m[5] is not None], pairs=[])}.items():
        labels = {label for label, _, _ in spec["rows"]}
        for label, fname, flags in spec["rows"]:
            for folder, seed in (("checkpoints", None), ("checkpoints/seed2", 2), ("elsewhere/seed1", 1)):
                python, script, *argv = tables.train_command(fname, flags, folder, seed)
                assert python == "python" and script in ("pretrain.py", "finetune.py"), (tab, label)
                if script == "finetune.py":
                    init = Path(argv[argv.index("--init") + 1])
                    assert init.parent == Path(folder) and init.name == ("ours_pretrain.pt" if "--recipe ours" in
                                                                         flags else "pretrain.pt"), (tab, label)
                    argv = [a for a in argv if a not in ("--init", str(init))]    # parse without reading a file
                cfg = pretrain.parse(argv) if script == "pretrain.py" else \
                    parse_config(finetune.Config, argv, finetune.__doc__, finetune.PRESETS, recipes=finetune.RECIPES)
                assert Path(cfg.out) == Path(folder) / fname and cfg.seed == (seed or 0), (tab, label)
                recipe = "ours" if fname.startswith("ours_") else "paper"               # named for its recipe
                assert cfg.recipe == recipe and ("--recipe ours" in flags) == (recipe == "ours"), (tab, label)
                assert tables.role(fname)[0] == script[:-3], (tab, label, fname)    # the stage the row's file holds
        if spec.get("no_offsets"):
            no_off = next(label for label, fname, _ in spec["rows"] if fname == spec["no_offsets"])
            labels.add(f"{no_off}; offsets removed at test")
        for a, b in spec["pairs"]:
            assert a in labels and b in labels, (tab, a, b)


def test_human_failure_figures_are_the_scenes_the_scorer_fails(tmp_path):
    """figures.human_failures (`--show`): one PNG for each of the first n samples whose human plan the scorer gives
    NC < 1 or DAC < 1, and every such index returned. One plan is driven 30 m to the left, off every road."""
    cfg = data.DataConfig(image_hw=None)
    scenes = [data.build_scene(cfg, np.random.default_rng([7, i]), f"tok{i:02d}") for i in range(3)]
    off = scenes[1].expert.copy()
    off[:, 1] += 30.0
    scenes[1] = dataclasses.replace(scenes[1], expert=off)
    human = [scorer.score(s.metric_cache, s.expert[None]) for s in scenes]
    fails = [i for i, r in enumerate(human) if r.no_at_fault_collisions[0] < 1 or r.drivable_area_compliance[0] < 1]
    assert 1 in fails and human[1].drivable_area_compliance[0] == 0
    assert figures.human_failures(tmp_path, scenes, human, n=1) == fails
    assert sorted(p.name for p in tmp_path.glob("*.png")) == [f"{scenes[fails[0]].token}.png"]


def test_footprint_check_matches_shapely():
    """evaluate.footprint_ok (the real-log footprint check) against shapely: a pose passes when its four box corners
    lie in the drivable area and its box meets no object box of the same keyframe. Scenes with the expert as driven,
    moved sideways (30 m: off every road), and with a car parked on its fourth pose."""
    cfg = data.DataConfig(image_hw=None)
    cases = []
    for i in range(4):
        sc = data.build_scene(cfg, np.random.default_rng([11, i]), f"tok{i}")
        for dy in (0.0, 3.5, 30.0):
            moved = sc.expert.copy()
            moved[:, 1] += dy
            cases.append(dataclasses.replace(sc, expert=moved))
        c, e = sc.metric_cache, sc.expert
        x, y, h = e[3] + np.r_[c.ego_rear_axle_to_center * np.cos(e[3, 2]),
                               c.ego_rear_axle_to_center * np.sin(e[3, 2]), 0.0]
        box = np.zeros((1, 11, 7))
        box[0, 4, :5] = x + 3.0, y + 1.0, h + 0.5, 4.5, 1.9                   # overlaps the ego box at pose 3 only
        present = np.zeros((1, 11), bool)
        present[0, 4] = True
        parked = dataclasses.replace(c, obj_boxes=np.concatenate([c.obj_boxes, box]),
                                     obj_present=np.concatenate([c.obj_present, present]))
        cases.append(dataclasses.replace(sc, metric_cache=parked))
    n_fail, got = 0, []
    for sc in cases:
        c, e = sc.metric_cache, sc.expert
        holes = c.drivable_holes or [[]] * len(c.drivable_polygons)
        road = unary_union([Polygon(p, h) for p, h in zip(c.drivable_polygons, holes)])
        C = c.ego_rear_axle_to_center
        corners = world.box_corners(e[:, 0] + C * np.cos(e[:, 2]), e[:, 1] + C * np.sin(e[:, 2]), e[:, 2],
                                    c.ego_length, c.ego_width)                 # (8, 4, 2)
        want = np.array([all(road.contains(Point(q)) for q in corners[k]) for k in range(8)])
        for m in range(len(c.obj_boxes)):
            for k in range(8):
                if c.obj_present[m, k + 1]:
                    ob = Polygon(world.box_corners(*c.obj_boxes[m, k + 1, :5]))
                    want[k] &= not Polygon(corners[k]).intersects(ob)
        got.append(evaluate.footprint_ok(sc))
        np.testing.assert_array_equal(got[-1], want)
        n_fail += (~want).sum()
    assert n_fail >= 4 * 8 + 4 and not any(ok[3] for ok in got[3::4])      # every parked car is seen


def test_per_seed_lists_each_seeds_mean_over_valid_scenes():
    """A row over seeds gets each seed's PDMS (the mean over its valid scenes, NaN = invalid); one-seed rows none."""
    rows = {"a": np.array([[1.0, 0.0, np.nan], [0.5, 0.75, 1.0]]), "b": np.array([[1.0, 1.0, 1.0]])}
    assert evaluate.per_seed(rows) == ["PDMS per seed: a 50.0 / 75.0"]
    assert evaluate.per_seed({"b": rows["b"]}) == []
