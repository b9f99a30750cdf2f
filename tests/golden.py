"""Golden PDM-score cases computed by NAVSIM's own v1.1 scorer (tests/fixtures/pdm_golden_cases.json).

`load_case(case)` turns one case of the `navsim-v1.1-pdm-oracle/1` format (global frame, see
shared/spec/pdm_golden/README.md) into the scorer's inputs. The MetricCache keeps NAVSIM's global frame: `ego[:3]` is
the global rear-axle pose, and candidates / reference stay relative to it, as NAVSIM's `relative_to_absolute_poses`
treats them, so the scorer runs the same arithmetic on the same large coordinates as NAVSIM.
"""
import json
from pathlib import Path
from typing import List, Tuple

import numpy as np

from scorer import MetricCache

FIXTURE = Path(__file__).parent / "fixtures" / "pdm_golden_cases.json"
LANE_TYPES = ("LANE", "LANE_CONNECTOR")


def load_cases(path=FIXTURE) -> List[dict]:
    """All cases of the fixture (plus `large_batch_case` when the file has one)."""
    data = json.loads(Path(path).read_text())
    assert data["format"].startswith("navsim-v1.1-pdm-oracle/"), data["format"]
    return data["cases"] + ([data["large_batch_case"]] if "large_batch_case" in data else [])


def load_case(case: dict) -> Tuple[MetricCache, np.ndarray]:
    """One golden case -> (MetricCache in the global frame with the case's reference, candidates (K, 8, 3))."""
    inp = case["inputs"]
    e = inp["ego"]
    ego = np.array([e["x"], e["y"], e["heading"], e["vx"], e["vy"], e["ax"], e["ay"]], np.float64)
    objects = inp["objects"]
    boxes = np.zeros((len(objects), 11, 7))
    present = np.zeros((len(objects), 11), bool)
    for i, o in enumerate(objects):
        if len(o["keyframes"]) != 11:
            raise ValueError(f"case {case['name']}: object {o['token']} has {len(o['keyframes'])} keyframes, expected 11")
        for k, kf in enumerate(o["keyframes"]):
            if kf is None:
                continue
            present[i, k] = True
            boxes[i, k] = (kf["x"], kf["y"], kf["heading"], o["length"], o["width"], kf.get("vx", 0.0), kf.get("vy", 0.0))
    drivable, dtypes, dholes, lanes, lane_ids, lholes = [], [], [], [], [], []
    for p in inp["map"]["polygons"]:
        ring = np.asarray(p["exterior"], np.float64)
        holes = [np.asarray(h, np.float64) for h in p.get("holes", [])]
        if p["type"] in LANE_TYPES:
            lanes.append(ring), lane_ids.append(p["id"]), lholes.append(holes)
        else:
            drivable.append(ring), dtypes.append(p["type"]), dholes.append(holes)
    ref = inp.get("reference")
    cache = MetricCache(
        ego=ego, obj_tokens=[o["token"] for o in objects], obj_types=[o["type"] for o in objects],
        obj_boxes=boxes, obj_present=present, drivable_polygons=drivable, drivable_types=dtypes,
        lane_polygons=lanes, lane_ids=lane_ids, route_lane_ids=list(inp["map"]["route_lane_ids"]),
        centerline=np.asarray(inp["map"]["centerline"], np.float64),
        reference=None if ref is None else np.asarray(ref["poses"], np.float64),
        drivable_holes=dholes, lane_holes=lholes)
    return cache.validate(), np.asarray(inp["candidates"], np.float64)
