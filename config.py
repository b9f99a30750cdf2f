"""The one command-line builder of the project: a dataclass becomes argparse flags, with presets, checks and replay.

    python pretrain.py --help                               # every field, its help, default and preset values
    python pretrain.py --data.n_train 4000 --loss.beta 0.2  # a nested field is --group.field (underscores)
    python pretrain.py --config runs/pretrain/config.json   # replay a run's saved config (flags still win)

Every script with flags (scorer.py, data.py, model.py, pretrain.py, finetune.py, evaluate.py) declares one
@dataclass of fields made with `arg` (a default and a one-line help each; the paper's value where it has one) and
calls `parse_config`. Values are taken in this order, later ones winning:
    dataclass default < --preset < --recipe < the script's own base (e.g. a checkpoint's config) < --config FILE
    < flags.
A preset sets sizes (cpu / paper); a recipe sets the method (paper: EMPlan as the paper states it, the dataclass
defaults; ours: the departures listed in the README). The recipe's name is the --recipe flag, else the --config
file's, else the base's (Stage II: the Stage I checkpoint's), else the field's default. A --config file of one recipe
with a --recipe flag naming the other is refused (the file's fields would silently win over the recipe's).
Impossible values (out of range, not among the choices, tuples of the wrong length, thresholds out of order) stop
the script before any work with one line (argparse's status 2). This file sits at the bottom of the project: it
imports only the standard library, so every other file may use it.
"""
import argparse
import json
import math
import typing
from dataclasses import MISSING, asdict, field, fields, is_dataclass
from pathlib import Path


# ----------------------------------------------------------------------------- declaring fields

def arg(default, help, *, choices=None, lo=None, hi=None, positive=False, length=None):
    """A dataclass field with a one-line help. choices: the allowed values; lo / hi: inclusive bounds; positive:
    must be > 0; length: exact length of a tuple field (for a Tuple[x, ...] hint; Tuple[int, int] fixes it anyway)."""
    meta = dict(help=help, choices=choices, lo=lo, hi=hi, positive=positive, length=length)
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple default for a sequence field (dataclass defaults must be immutable)")
    return field(default=default, metadata=meta)


def nested(cls, only=None, exclude=()):
    """A nested config group (--group.field flags). only: the sub-fields shown as flags (the others come from
    elsewhere at run time, e.g. a checkpoint); exclude: sub-fields a script derives itself and never takes as flags."""
    return field(default_factory=cls, metadata=dict(only=only, exclude=tuple(exclude)))


class ConfigError(ValueError):
    """An impossible config value; the message names the flag."""


# ----------------------------------------------------------------------------- dict <-> dataclass

def to_dict(cfg):
    """The config as plain JSON-able nested dicts (tuples become lists), as config.json and checkpoints hold it."""
    return json.loads(json.dumps(asdict(cfg)))


def from_dict(cls, d, where="config"):
    """A dataclass from a nested dict (lists become tuples). Unknown keys are an error naming them."""
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)} of {cls.__name__}")
    kw = {}
    for k, v in d.items():
        sub = _nested_type(cls, k)
        if sub is not None and isinstance(v, dict):
            kw[k] = from_dict(sub, v, f"{where}.{k}")
        else:
            kw[k] = tuple(v) if isinstance(v, list) else v
    return cls(**kw)


def _nested_type(cls, name):
    f = next(f for f in fields(cls) if f.name == name)
    if f.default_factory is not MISSING and is_dataclass(f.default_factory):
        return f.default_factory
    return None


def flatten(d, prefix=""):
    """{'model': {'d_model': 128}} -> {'model.d_model': 128}."""
    out = {}
    for k, v in d.items():
        out.update(flatten(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
    return out


def set_field(cfg, key, value):
    """cfg.<dotted key> = value (a list becomes a tuple where the field holds a tuple). Only dataclass fields are
    set: a key naming no field (or a method), a group that is not one, or a group given as a value is a ConfigError."""
    *path, name = key.split(".")
    obj, where = cfg, ""
    for p in path:
        if p not in {f.name for f in fields(obj)} or not is_dataclass(getattr(obj, p)):
            raise ConfigError(f"unknown group {where}{p} (in {key})")
        obj, where = getattr(obj, p), f"{where}{p}."
    if name not in {f.name for f in fields(obj)}:
        raise ConfigError(f"unknown field {key}")
    old = getattr(obj, name)
    if is_dataclass(old):
        raise ConfigError(f"{key} is a group of fields: give it as an object of them, not {value!r}")
    setattr(obj, name, tuple(value) if isinstance(old, tuple) and isinstance(value, (list, tuple)) else value)


# ----------------------------------------------------------------------------- checks

def check_config(cfg, prefix=""):
    """Raise ConfigError naming the first impossible value: each field's declared choices / bounds / length, then
    each (nested) dataclass's own cross-field `check()` (a list of problems, e.g. thresholds out of order)."""
    hints = typing.get_type_hints(type(cfg))
    for f in fields(cfg):
        v, name, m = getattr(cfg, f.name), "--" + prefix + f.name, f.metadata
        if is_dataclass(v):
            check_config(v, prefix + f.name + ".")
            continue
        want_type = _type_error(v, f.default, hints.get(f.name))
        if want_type:
            raise ConfigError(f"{name} takes {want_type}, got {v!r}")
        if m.get("choices") is not None and v not in m["choices"]:
            raise ConfigError(f"{name} must be one of {', '.join(map(str, m['choices']))}, got {v!r}")
        items = v if isinstance(v, tuple) else (v,)
        want = m.get("length") or _fixed_length(hints.get(f.name))
        if isinstance(v, tuple) and want and len(v) != want:
            raise ConfigError(f"{name} takes {want} values, got {len(v)}: {' '.join(map(str, v))}")
        for x in items:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                continue
            if isinstance(x, float) and not math.isfinite(x):
                raise ConfigError(f"{name} must be a finite number, got {x}")
            if m.get("lo") is not None and x < m["lo"]:
                raise ConfigError(f"{name} must be >= {m['lo']}, got {x}")
            if m.get("hi") is not None and x > m["hi"]:
                raise ConfigError(f"{name} must be <= {m['hi']}, got {x}")
            if m.get("positive") and not x > 0:
                raise ConfigError(f"{name} must be > 0, got {x}")
    for problem in (cfg.check() if hasattr(cfg, "check") else []):
        raise ConfigError(problem if problem.startswith("--") else f"--{prefix}{problem}")


def _type_error(v, default, hint):
    """None if v has the type of the field's default (an int is a float; a tuple's items have its hint's item
    type), else what the field takes. Catches the values a --config file or a checkpoint may hold: flags are
    typed by argparse already."""
    if default is MISSING or default is None:
        return None
    if isinstance(default, tuple):
        item = next((a for a in typing.get_args(hint) if a is not Ellipsis), float)
        ok = isinstance(v, tuple) and all(_is(x, item) for x in v)
        return None if ok else f"a list of {item.__name__} values"
    return None if _is(v, type(default)) else f"a value of type {type(default).__name__}"


def _is(x, t):
    """isinstance for config values: bool is not an int, an int is a float."""
    if t is float:
        return isinstance(x, (int, float)) and not isinstance(x, bool)
    if t is int:
        return isinstance(x, int) and not isinstance(x, bool)
    return isinstance(x, t)


def _fixed_length(hint):
    """Tuple[int, int] -> 2; Tuple[int, ...] or no hint -> None."""
    args = typing.get_args(hint)
    return None if not args or Ellipsis in args else len(args)


# ----------------------------------------------------------------------------- argparse

def _str2bool(s):
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}")


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        """One line on stderr and status 2 (argparse would print the whole usage first)."""
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _add_flags(p, obj, prefix, overlays, only=None, exclude=()):
    """overlays: {"preset cpu": {dotted field: value}, "recipe ours": {...}, ...}, shown in each field's help."""
    hints = typing.get_type_hints(type(obj))
    for f in fields(obj):
        v, name = getattr(obj, f.name), prefix + f.name
        if (only is not None and f.name not in only) or f.name in exclude:
            continue
        if is_dataclass(v):
            _add_flags(p, v, name + ".", overlays, f.metadata.get("only"), f.metadata.get("exclude", ()))
            continue
        shown = "; ".join(f"{k}: {_show(o[name])}" for k, o in overlays.items() if name in o)
        help_ = f"{f.metadata.get('help', '')} [default {_show(v)}{'; ' + shown if shown else ''}]"
        kw = dict(default=argparse.SUPPRESS, dest=name, help=help_.replace("%", "%%"))
        if f.metadata.get("choices") is not None:
            kw["choices"] = f.metadata["choices"]
        if isinstance(v, bool):
            kw.update(type=_str2bool, nargs="?", const=True, metavar="true|false")   # a bare --flag means true
        elif isinstance(v, tuple):
            item = [a for a in typing.get_args(hints.get(f.name)) if a is not Ellipsis]
            kw.update(nargs="*" if not v else "+", type=item[0] if item else (type(v[0]) if v else float))
        else:
            kw["type"] = type(v)
        p.add_argument("--" + name, **kw)


def _show(v):
    return " ".join(map(str, v)) if isinstance(v, (tuple, list)) else v


def flag_names(cls):
    """The dotted field names `parse_config(cls)` takes as flags (for --help listings and tests)."""
    p = _Parser(allow_abbrev=False)
    _add_flags(p, cls(), "", {})
    return [a.dest for a in p._actions if a.dest != "help"]


def parse_config(cls, argv=None, doc=None, presets=None, base=None, recipes=None, outputs=()):
    """The script's config from the command line (see the module docstring for the order of precedence).
    presets: {name: {dotted field: value}}, the first one is the default; recipes: {name: {dotted field: value}}
    for a `recipe` field of `cls` (its choices); base: a nested dict of values the script supplies (e.g. the data
    and model config of a Stage I checkpoint); outputs: the fields naming what the run writes (e.g. out, run_dir),
    which a --config replay never takes from its file: a replay writes where its flags say or at the defaults, and
    an output file that exists there is refused unless given as a flag (or --resume). Returns an instance of
    `cls`."""
    presets, recipes = presets or {}, recipes or {}
    p = _Parser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False,
                usage="%(prog)s [--preset NAME] [--config FILE] [--field value ...] (fields below)" if presets else
                "%(prog)s [--config FILE] [--field value ...] (fields below)")
    if presets:
        p.add_argument("--preset", default=next(iter(presets)), choices=list(presets),
                       help=f"size preset applied before the flags [default {next(iter(presets))}]")
    p.add_argument("--config", default="", metavar="FILE", help="replay the config.json of an earlier run (its "
                   "values replace the defaults and the preset; flags given here still win)")
    _add_flags(p, cls(), "", {**{f"preset {k}": v for k, v in presets.items()},
                              **{f"recipe {k}": v for k, v in recipes.items() if v}})
    args = vars(p.parse_args(argv))
    cfg = cls()
    try:
        overlays, saved = [presets.get(args.pop("preset", None), {}), flatten(base or {})], {}
        path = args.pop("config")
        if path:
            try:
                saved = json.loads(Path(path).read_text())
            except (OSError, ValueError) as e:
                raise ConfigError(f"--config {path}: not a readable config.json ({e})") from None
            if not isinstance(saved, dict):
                raise ConfigError(f"--config {path}: not a config.json (it holds a {type(saved).__name__}, not an "
                                  "object of fields)")
            overlays.append({k: v for k, v in flatten(saved).items() if k not in outputs})   # never its paths
        if path and "recipe" in args and saved.get("recipe", args["recipe"]) != args["recipe"]:
            raise ConfigError(f"--config {path} replays a run of recipe {saved['recipe']}, whose fields would override "
                              f"--recipe {args['recipe']}'s; nothing was run: drop --recipe to replay it, or drop "
                              "--config to train the recipe")
        if recipes:                                   # the recipe's values: after the preset, before the base
            name = args.get("recipe") or saved.get("recipe") or (base or {}).get("recipe") or cfg.recipe
            if name not in recipes:
                raise ConfigError(f"--recipe must be one of {', '.join(recipes)}, got {name!r}")
            overlays.insert(1, recipes[name])
        for overlay in overlays + [args]:
            for k, v in overlay.items():
                try:
                    set_field(cfg, k, v)
                except ConfigError as e:
                    raise ConfigError(f"--config {path}: {e}" if path and overlay is overlays[-1] else str(e)) from None
        check_config(cfg)
        cfg.replayed_from = path                      # the --config file (not a field): a run never writes over it
        for k in outputs if path and not args.get("resume") else ():          # a replay over a finished run
            value = getattr(cfg, k)
            if k not in args and isinstance(value, str) and value and Path(value).is_file():
                raise ConfigError(f"--config {path} replays a run, and --{k} {value} exists; nothing was changed: "
                                  f"pass --{k} (a new path; or this one with --overwrite true to write over it) or "
                                  "--resume")
    except ConfigError as e:
        p.error(str(e))
    return cfg
