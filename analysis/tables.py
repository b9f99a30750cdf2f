"""The rows of the paper's tables as this benchmark trains them: each row's checkpoint file, the flags that make it,
the pairs compared, and what a checkpoint must hold to stand for its row.

    from analysis import tables
    tables.train_command("abl_nosf.pt", "--loss.sup score", "checkpoints/seed1", 1)   # the run of a row and seed
    tables.planned_runs(Path("checkpoints"), (0, 1, 2), ablations=True)             # evaluate.py --train_missing
    tables.mismatch(checkpoint["config"], "pretrain.pt")                             # labels by content

Table I (METHODS) has the paper's columns; the ablation tables (ABLATIONS) test the paper's claims on the paper's
recipe (IV, V, VI) and each of our departures on our recipe (D, and the optional design rows E). evaluate.py scores
and prints them; analysis/experiments.py trains what is missing.
"""
import shlex
from pathlib import Path


# Table I rows: name, Input, Supervision, Anchor (paper's columns), how it plans (a rule, or the checkpoint file of a
# trained row), and for a trained row the flags that make it (train_command adds --seed, --init and --out). EMPlan in
# both recipes: the paper's (the defaults) and ours (--recipe ours), each without and with Stage II.
PAPER, OURS = "EMPlan (paper recipe)", "EMPlan (--recipe ours)"
METHODS = [
    ("Human", "-", "-", "-", "expert", None),
    ("PDM-Closed", "Perception GT", "-", "-", "pdm_closed", None),
    ("Anchor nearest the expert", "Human future", "-", "256", "nearest_anchor", None),
    ("Constant Velocity", "Ego status", "-", "-", "constant_velocity", None),
    ("Ego-status MLP", "Ego status", "Human", "-", "ego_mlp.pt", "--variant ego_mlp"),
    ("TransFuser-like", "C", "Human", "-", "transfuser.pt", "--variant single"),
    ("Hydra-MDP-like", "C", "Human & Rule", "8192", "hydra_dense.pt", "--variant dense"),
    ("EMPlan w/o FT (paper recipe)", "C", "Human & Rule", "256", "pretrain.pt", ""),
    (PAPER, "C", "Human & Rule", "256", "finetune.pt", ""),
    ("EMPlan w/o FT (--recipe ours)", "C", "Human & Rule", "256", "ours_pretrain.pt", "--recipe ours"),
    (OURS, "C", "Human & Rule", "256", "ours_finetune.pt", "--recipe ours"),
]
# Ablation tables: title, rows (label, checkpoint file, the flags that make it), the pairs whose per-scene difference
# is reported with its bootstrap CI, and (Table IV) the checkpoint whose offsets are also taken away at test time.
# Tables IV-VI test the paper's claims on the paper's recipe; table D tests each of our departures on our recipe;
# table E holds further design rows of our recipe (read when present, never trained by --train_missing).
W_O_FT, KTO_RS = "w/o Fine-tuning", "KTO + Reward Sup. (paper recipe)"
OURS_1, OURS_2 = "ours, w/o FT (--recipe ours)", "ours, EMPlan (--recipe ours)"
REF_ONLY = "KTO + Reward Sup., candidates from pi_ref only"
ABLATIONS = {
    "IV": dict(title="offset refinement and SFLoss (paper recipe, Stage I models)", rows=[
        ("offset off, SFLoss off", "abl_nooffset_nosf.pt", "--model.use_offset false --loss.sim_focal false"),
        ("offset on, SFLoss off", "abl_nosf.pt", "--loss.sim_focal false"),
        ("offset on, SFLoss off, BCE at the focal loss's gradient scale", "abl_nosf_matched.pt",
         "--loss.sim_focal false --loss.lambda_sim 1.14 1.36 0.68 0.68 0.23"),
        ("offset on, SFLoss on (paper recipe)", "pretrain.pt", "")],
        pairs=[("offset on, SFLoss off", "offset off, SFLoss off"),
               ("offset on, SFLoss on (paper recipe)", "offset on, SFLoss off"),
               ("offset on, SFLoss on (paper recipe)", "offset on, SFLoss off, BCE at the focal loss's gradient scale"),
               ("offset on, SFLoss on (paper recipe)", "offset on, SFLoss on (paper recipe); offsets removed at test")],
        no_offsets="pretrain.pt"),
    "V": dict(title="number of anchors N (paper recipe, Stage I models; N = 128 and 256 by k-means on the training "
                    "experts, N = 512 on an augmented pool of them: data.DataConfig.anchor_sizes)", rows=[
        ("N = 128", "abl_n128.pt", "--model.n_anchors 128"),
        ("N = 256", "pretrain.pt", ""),
        ("N = 512", "abl_n512.pt", "--model.n_anchors 512")],
        pairs=[("N = 256", "N = 128"), ("N = 512", "N = 256")]),
    "VI": dict(title="the fine-tuning objective (paper recipe; every Stage II row from the same Stage I models)", rows=[
        (W_O_FT, "pretrain.pt", ""),
        ("KTO + Score Sup.", "finetune_scoresup.pt", "--loss.sup score"),
        (KTO_RS, "finetune.pt", ""),
        ("Reward Sup. alone (no KTO)", "finetune_nokto.pt", "--loss.lambda_kto 0"),
        ("KTO alone (no reward sup.)", "finetune_nosup.pt", "--loss.sup none"),
        (REF_ONLY, "finetune_refonly.pt", "--round_every 10")],
        pairs=[("KTO + Score Sup.", W_O_FT), (KTO_RS, W_O_FT), (KTO_RS, "KTO + Score Sup."),
               (KTO_RS, "Reward Sup. alone (no KTO)"), (KTO_RS, "KTO alone (no reward sup.)"),
               ("KTO alone (no reward sup.)", W_O_FT), (KTO_RS, REF_ONLY)]),
    "D": dict(name="Our recipe", title="each departure from the paper taken away alone (--recipe ours)", rows=[
        ("w/o FT, the paper's recipe", "pretrain.pt", ""),
        ("w/o FT, without the scored trajectory's Fourier input", "ours_scoreraw.pt",
         "--recipe ours --model.score_refined false"),
        ("w/o FT, without the BEV along the trajectory", "ours_notrajbev.pt", "--recipe ours --model.traj_bev false"),
        ("w/o FT, without refined targets (the anchors' S*_sim)", "ours_norefine.pt",
         "--recipe ours --refine_every 0"),
        ("w/o FT, anchors by k-means on the training experts", "ours_trainanchors.pt",
         "--recipe ours --data.anchor_pool 0 --data.root data/synthetic"),
        (OURS_1, "ours_pretrain.pt", "--recipe ours"),
        ("EMPlan, the paper's recipe", "finetune.pt", ""),
        ("EMPlan, Stage II without L_sim", "ours_finetune_nosim.pt", "--recipe ours --loss.sim_ft 0"),
        ("EMPlan, Stage II without L_im", "ours_finetune_noim.pt", "--recipe ours --loss.im_ft 0"),
        (OURS_2, "ours_finetune.pt", "--recipe ours")],
        pairs=[(OURS_1, "w/o FT, the paper's recipe"),
               (OURS_1, "w/o FT, without the scored trajectory's Fourier input"),
               (OURS_1, "w/o FT, without the BEV along the trajectory"),
               (OURS_1, "w/o FT, without refined targets (the anchors' S*_sim)"),
               (OURS_1, "w/o FT, anchors by k-means on the training experts"),
               (OURS_2, "EMPlan, the paper's recipe"),
               (OURS_2, "EMPlan, Stage II without L_sim"),
               (OURS_2, "EMPlan, Stage II without L_im")]),
    "E": dict(name="Further design rows", title="of our recipe (--recipe ours; Stage I unless noted)", optional=True,
              rows=[
        ("tau_im = 0.35 m (WoTE's temperature in our d)", "ours_tau035.pt", "--recipe ours --loss.tau_im 0.35"),
        ("tau_im = 0.5 m", "ours_tau05.pt", "--recipe ours --loss.tau_im 0.5"),
        ("2,400 training scenes, 6 epochs (the same steps)", "ours_n2400.pt",
         "--recipe ours --data.n_train 2400 --data.root data/synthetic_ours_n2400 --epochs 6 --refine_every 2"),
        ("the frame 0.5 s earlier as input", "ours_pastframe.pt",
         "--recipe ours --data.past_frame true --data.root data/synthetic_ours_past"),
        ("fine BEV grid 32 x 64 (bev_fine_up 2, as --preset paper)", "ours_fine2.pt",
         "--recipe ours --model.bev_fine_up 2"),
        ("BEV 64 m ahead (128 x 128 pixels, 16 x 16 scene tokens)", "ours_bev64.pt",
         "--recipe ours --data.bev_hw 128 128 --data.root data/synthetic_ours_bev64 --model.env_hw 16 16"),
        (OURS_1, "ours_pretrain.pt", "--recipe ours"),
        ("EMPlan, balanced lambda_D = 3.2", "ours_finetune_balanced.pt", "--recipe ours --loss.lambda_D 3.2"),
        ("EMPlan, no KTO", "ours_finetune_nokto.pt", "--recipe ours --loss.lambda_kto 0"),
        ("EMPlan, new candidates every epoch", "ours_finetune_r1.pt", "--recipe ours --round_every 1"),
        ("EMPlan, reward sup. through S_im only", "ours_finetune_supim.pt", "--recipe ours --loss.sup_heads im"),
        (OURS_2, "ours_finetune.pt", "--recipe ours")],
        pairs=[(OURS_1, "tau_im = 0.35 m (WoTE's temperature in our d)"), (OURS_1, "tau_im = 0.5 m"),
               ("2,400 training scenes, 6 epochs (the same steps)", OURS_1),
               ("the frame 0.5 s earlier as input", OURS_1),
               ("fine BEV grid 32 x 64 (bev_fine_up 2, as --preset paper)", OURS_1),
               ("BEV 64 m ahead (128 x 128 pixels, 16 x 16 scene tokens)", OURS_1),
               (OURS_2, "EMPlan, balanced lambda_D = 3.2"), (OURS_2, "EMPlan, no KTO"),
               ("EMPlan, new candidates every epoch", OURS_2), (OURS_2, "EMPlan, reward sup. through S_im only")]),
}


def train_command(fname, flags, folder, seed=None):
    """The command that trains a row's checkpoint folder/fname: its script (finetune*.pt: Stage II from the Stage I
    checkpoint of its recipe in the same folder), --seed when given, the row's flags, --out (its run folder is the
    default one of that --out)."""
    folder, stage2 = Path(folder), "finetune" in fname
    argv = ["python", "finetune.py" if stage2 else "pretrain.py"] + (["--seed", str(seed)] if seed is not None else [])
    argv += flags.split()
    if stage2:
        argv += ["--init", str(folder / ("ours_pretrain.pt" if "--recipe ours" in flags else "pretrain.pt"))]
    return argv + ["--out", str(folder / fname)]


TABLE1_FILES = tuple(how for *_, how, flags in METHODS if flags is not None)   # the trained rows of Table I
# Table I directions reported with their paired CI
TABLE1_PAIRS = [(PAPER, "EMPlan w/o FT (paper recipe)"), (OURS, "EMPlan w/o FT (--recipe ours)"), (OURS, PAPER),
                ("EMPlan w/o FT (--recipe ours)", "EMPlan w/o FT (paper recipe)"), (PAPER, "Hydra-MDP-like"),
                ("EMPlan w/o FT (paper recipe)", "TransFuser-like"), (PAPER, "TransFuser-like"),
                (PAPER, "Anchor nearest the expert"),
                (OURS, "Anchor nearest the expert")]


# The paper's PDMS of the rows it has (navtest; Table I, and Tables IV, V, VI for the ablations): a compared pair of
# two such rows is printed beside the paper's difference. EMPlan w/o FT is Table VI's "w/o Fine-tuning".
PAPER_PDMS = {"Human": 94.8, "PDM-Closed": 89.1, "TransFuser-like": 84.0, "Hydra-MDP-like": 86.5, PAPER: 89.6,
              "EMPlan w/o FT (paper recipe)": 88.3,
              "offset off, SFLoss off": 81.6, "offset on, SFLoss off": 87.8, "offset on, SFLoss on (paper recipe)": 88.3,
              "N = 128": 88.2, "N = 256": 88.3, "N = 512": 88.4,
              W_O_FT: 88.3, "KTO + Score Sup.": 89.0, KTO_RS: 89.6}


def seed_paths(ckdir, fname, seeds):
    """The checkpoint of a row: <ckdir>/<fname>, or <ckdir>/seed<s>/<fname> for each seed."""
    return [ckdir / f"seed{s}" / fname for s in seeds] if seeds else [ckdir / fname]


ROLES = {"ego_mlp.pt": "ego_mlp", "transfuser.pt": "single", "hydra_dense.pt": "dense"}   # other files: EMPlan


def role(fname):
    """(stage, variant) the checkpoint file of a METHODS / ABLATIONS row must hold: Stage II only in finetune*.pt."""
    return ("finetune" if "finetune" in fname else "pretrain"), ROLES.get(fname, "emplan")


def planned_runs(ckdir, seeds, ablations):
    """Every trained row's run in the order of the tables (Table I, its EMPlan rows first: the other tables start
    from them; with `ablations` then IV, V, VI, D; the optional table E is never trained), per seed, each checkpoint
    once."""
    from analysis.experiments import Run
    rows = [(how, flags) for *_, how, flags in METHODS if flags is not None]
    rows = [r for r in rows if "--variant" not in r[1]] + [r for r in rows if "--variant" in r[1]]   # EMPlan first
    if ablations:
        rows += [(fname, flags) for spec in ABLATIONS.values() if not spec.get("optional")
                 for _, fname, flags in spec["rows"]]
    runs, seen = [], set()
    for fname, flags in rows:
        for seed, path in zip(seeds or [None], seed_paths(ckdir, fname, seeds)):
            if path in seen:
                continue
            seen.add(path)
            argv = train_command(fname, flags, path.parent, seed)
            needs = Path(argv[argv.index("--init") + 1]) if "--init" in argv else None
            runs.append(Run(str(path.relative_to(ckdir)), argv, path, needs))
    return runs


# ----------------------------------------------------------------------------- labels by content

SKIP = ("data.root",)      # a cache may be moved or copied: where it lies is no part of what a row trained


def flag_values(flags):
    """'--model.use_offset false --loss.lambda_sim 1 2' -> {'model.use_offset': False, 'loss.lambda_sim': [1, 2]}."""
    out, key = {}, None
    for tok in shlex.split(flags):
        if tok.startswith("--"):
            key = tok[2:]
            out[key] = []
        else:
            out[key].append(tok)
    return {k: norm(v[0] if len(v) == 1 else v) for k, v in out.items() if k not in SKIP}


def norm(v):
    """A flag's value as the config holds it (bools, numbers, lists of them, strings); config values pass as they
    are (a number compares equal whatever its type: 0 == 0.0)."""
    if isinstance(v, (list, tuple)):
        return [norm(x) for x in v]
    if not isinstance(v, str):
        return v
    if v.lower() in ("true", "false"):
        return v.lower() == "true"
    for number in (int, float):
        try:
            return number(v)
        except ValueError:
            pass
    return v


def flat(config, prefix=""):
    out = {}
    for k, v in config.items():
        out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: norm(v)})
    return out


def rows_of(fname):
    """Every (table, label, flags, rows of its table) in which the checkpoint file fname stands."""
    groups = [("Table I", [(m[0], m[4], m[5]) for m in METHODS if m[5] is not None])]
    groups += [(f"Table {k}", spec["rows"]) for k, spec in ABLATIONS.items()]
    return [(table, label, flags, rows) for table, rows in groups for label, f, flags in rows if f == fname]


def mismatch(config, fname):
    """Why a checkpoint's config cannot stand for the rows of file fname, in one phrase, or None. A row's checkpoint
    must hold its recipe and every field its flags set; and, for every field another row of its table with the same
    script and recipe sets, a value other than that row's (else it is that row's checkpoint under this name)."""
    have = flat(config)
    recipe = have.get("recipe", "paper")
    for table, label, flags, rows in rows_of(fname):
        want_recipe = "ours" if "--recipe ours" in flags else "paper"
        if recipe != want_recipe:
            return f"recipe {recipe}, but its row '{label}' ({table}) is of recipe {want_recipe}"
        own = flag_values(flags)
        for k, v in own.items():
            if k != "recipe" and have.get(k) != v:
                return f"{k} = {have.get(k)}, but its row '{label}' ({table}) sets {v}"
        for other_label, other, other_flags in rows:
            if other == fname or role(other)[0] != role(fname)[0] or \
                    ("--recipe ours" in other_flags) != ("--recipe ours" in flags):
                continue
            for k, v in flag_values(other_flags).items():
                if k not in own and k != "recipe" and have.get(k) == v:
                    return f"{k} = {v}, the setting of the row '{other_label}' ({table}, {other}), not of its row " \
                           f"'{label}'"
    return None
