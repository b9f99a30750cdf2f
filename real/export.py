"""The planner export that real/navsim_bridge.py's EMPlanAgent runs inside NAVSIM's own environment.

    python evaluate.py --export $NAVSIM_EXP_ROOT/emplan/emplan_navsim.pt   # EMPlan of checkpoints/ (docs/navsim.md)

A dict of plain tensors and a JSON string that torch.load(weights_only=True) reads under NAVSIM v1.1's torch 2.0.1 /
numpy 1.23: no numpy arrays, no pickled classes of this project.
"""
import dataclasses
import json
import os
from pathlib import Path

import torch

from common import check_outputs, check_writable, load_checkpoint


def export_agent(ckdir, path):
    """real/navsim_bridge.py's planner export of EMPlan's checkpoint (finetune.pt, else pretrain.pt, of ckdir): a dict of
    plain tensors and a string, {state_dict, anchors (N, 8, 3), config (JSON: model config, data sizes, source)},
    that torch.load(weights_only=True) reads under NAVSIM's torch 2.0.1 / numpy 1.23 (no numpy arrays, no pickled
    classes). A planner that reads the ground-truth BEV is refused: no NAVSIM agent is given it."""
    check_outputs({"--export": path}, {"--ckpt_dir": ckdir})
    if Path(path).is_dir():
        raise SystemExit(f"--export {path} is a folder; name the file to write (nothing was changed)")
    if Path(path).exists() and not is_agent_export(path):
        raise SystemExit(f"--export {path} exists and is not a planner export this project wrote; nothing was "
                         "changed: choose another --export")
    check_writable(Path(path).parent, flag="--export")
    src = next((Path(ckdir) / n for n in ("finetune.pt", "pretrain.pt") if (Path(ckdir) / n).is_file()), None)
    if src is None:
        raise SystemExit(f"--export: no finetune.pt or pretrain.pt in {ckdir} (train one first, see the README; or "
                         "pass --ckpt_dir)")
    net, ckpt = load_checkpoint(src)
    if net.cfg.input_mode == "bev" and net.cfg.variant != "ego_mlp":
        raise SystemExit(f"--export: {src} reads the ground-truth BEV raster (--model.input_mode bev), a privileged "
                         "input no NAVSIM agent gets; export a camera-input planner")
    bad = [k for k, v in net.state_dict().items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise SystemExit(f"--export: {src} has non-finite weights ({', '.join(bad[:2])}); nothing was exported: "
                         "retrain it")
    data_cfg = ckpt["config"].get("data", {})
    config = dict(format="emplan-navsim-agent/1", model=json.loads(json.dumps(dataclasses.asdict(net.cfg))),
                  data={k: data_cfg.get(k) for k in ("image_hw", "bev_hw", "bev_res")}, checkpoint=str(src),
                  stage=ckpt.get("stage"), epoch=ckpt.get("epoch"))
    anchors = ckpt["anchors"] if ckpt.get("anchors") is not None else torch.zeros(0, 8, 3)
    export = {"state_dict": {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()},
              "anchors": torch.as_tensor(anchors).float().contiguous(), "config": json.dumps(config)}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        torch.save(export, tmp)
        torch.load(tmp, map_location="cpu", weights_only=True)              # what the bridge will do
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return src, Path(path)


def is_agent_export(path) -> bool:
    """Whether a file is a planner export this project wrote (export_agent: weights only, its config naming the
    format)."""
    try:
        ex = torch.load(path, map_location="cpu", weights_only=True)
        return json.loads(ex["config"])["format"].startswith("emplan-navsim-agent/")
    except Exception:  # noqa: BLE001 (whatever a foreign file makes torch.load raise)
        return False
