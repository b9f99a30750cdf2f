"""Golden cases scored by NAVSIM's own code, turned into scorer inputs.

    tests/fixtures/pdm_golden_cases.json     NAVSIM v1.1 PDMS   (format navsim-v1.1-pdm-oracle/1)   load_case
    tests/fixtures/epdms_golden_cases.json   NAVSIM v2 EPDMS    (format navsim-v2-epdms-golden/1)   load_case_v2

Both keep NAVSIM's global frame: the MetricCache's `ego[:3]` is the global rear-axle pose, and candidates,
reference and human plans stay relative to it, as NAVSIM's `relative_to_absolute_poses` treats them, so the scorer
runs the same arithmetic on the same large coordinates as NAVSIM. The v2 fixture is the shared golden file with the
per-row simulated-state debug arrays dropped except for each case's first row (see its "fixture_note").
"""
import json
from pathlib import Path
from typing import List, Tuple

import numpy as np

from scorer import MetricCache

FIXTURE = Path(__file__).parent / "fixtures" / "pdm_golden_cases.json"
FIXTURE_V2 = Path(__file__).parent / "fixtures" / "epdms_golden_cases.json"
LANE_TYPES = ("LANE", "LANE_CONNECTOR")


def load_cases(path=FIXTURE) -> List[dict]:
    """All v1.1 cases of the fixture (plus `large_batch_case` when the file has one)."""
    data = json.loads(Path(path).read_text())
    assert data["format"].startswith("navsim-v1.1-pdm-oracle/"), data["format"]
    return data["cases"] + ([data["large_batch_case"]] if "large_batch_case" in data else [])


def load_cases_v2(path=FIXTURE_V2) -> List[dict]:
    """All v2 (EPDMS) cases of the fixture."""
    data = json.loads(Path(path).read_text())
    assert data["format"].startswith("navsim-v2-epdms-golden/"), data["format"]
    return data["cases"]


def _ego(e) -> np.ndarray:
    return np.array([e["x"], e["y"], e["heading"], e["vx"], e["vy"], e["ax"], e["ay"]], np.float64)


def _cache(case: dict, n_keyframes: int) -> MetricCache:
    """The MetricCache of a case whose objects have n_keyframes keyframes at 2 Hz (the rest of the 11 absent)."""
    inp = case["inputs"]
    objects = inp["objects"]
    boxes = np.zeros((len(objects), 11, 7))
    present = np.zeros((len(objects), 11), bool)
    for i, o in enumerate(objects):
        if len(o["keyframes"]) != n_keyframes:
            raise ValueError(f"case {case['name']}: object {o['token']} has {len(o['keyframes'])} keyframes, "
                             f"expected {n_keyframes}")
        for k, kf in enumerate(o["keyframes"]):
            if kf is None:
                continue
            present[i, k] = True
            boxes[i, k] = (kf["x"], kf["y"], kf["heading"], o["length"], o["width"], kf.get("vx", 0.0),
                           kf.get("vy", 0.0))
    drivable, dtypes, dholes, lanes, lane_ids, lholes = [], [], [], [], [], []
    for p in inp["map"]["polygons"]:
        ring = np.asarray(p["exterior"], np.float64)
        holes = [np.asarray(h, np.float64) for h in p.get("holes", [])]
        if p["type"] in LANE_TYPES:
            lanes.append(ring), lane_ids.append(p["id"]), lholes.append(holes)
        else:
            drivable.append(ring), dtypes.append(p["type"]), dholes.append(holes)
    ref = inp.get("reference")
    return MetricCache(
        ego=_ego(inp["ego"]), obj_tokens=[o["token"] for o in objects], obj_types=[o["type"] for o in objects],
        obj_boxes=boxes, obj_present=present, drivable_polygons=drivable, drivable_types=dtypes,
        lane_polygons=lanes, lane_ids=lane_ids, route_lane_ids=list(inp["map"]["route_lane_ids"]),
        centerline=np.asarray(inp["map"]["centerline"], np.float64),
        reference=None if ref is None else np.asarray(ref["poses"], np.float64),
        drivable_holes=dholes, lane_holes=lholes)


def load_case(case: dict) -> Tuple[MetricCache, np.ndarray]:
    """One v1.1 golden case -> (MetricCache in the global frame with the case's reference, candidates (K, 8, 3))."""
    return _cache(case, 11).validate(), np.asarray(case["inputs"]["candidates"], np.float64)


def load_case_v2(case: dict) -> Tuple[MetricCache, np.ndarray, dict]:
    """One v2 golden case -> (cache, candidates (K, 8, 3), kwargs) such that
    `scorer.score(cache, candidates, version="v2", **kwargs)` reproduces the case's `outputs.pairwise`.

    The 9 object keyframes (0..4 s) fill keyframes 0..8 of the cache's 11 (9, 10 absent: v2 never reads them); the
    9 light states per lane connector likewise (keyframes 9, 10 repeat the last); the light polygon is the
    LANE_CONNECTOR polygon of that id; `ego_history` (-1.5, -1.0, -0.5 s) becomes `past_ego_states`. kwargs: `human`
    (None for synthetic scenes: no filter) and `previous` = (previous-frame ego, its plans) (None without one)."""
    inp = case["inputs"]
    cache = _cache(case, 9)
    lanes = dict(zip(cache.lane_ids, cache.lane_polygons))
    lights = inp["traffic_lights"]
    cache.light_lane_ids = [light["lane_connector_id"] for light in lights]
    cache.light_polygons = [lanes[light["lane_connector_id"]] for light in lights]
    cache.light_red = np.array([light["red"] + [light["red"][-1]] * 2 for light in lights], bool).reshape(-1, 11)
    cache.past_ego_states = np.array([_ego(e) for e in inp["ego_history"]])
    synthetic = inp["scene_type"] == "synthetic"
    human = None if synthetic or inp["human"] is None else np.asarray(inp["human"]["poses"], np.float64)
    prev = inp["previous_frame"]
    previous = None if synthetic or prev is None else (_ego(prev["ego"]), np.asarray(prev["plans"], np.float64))
    return cache.validate(), np.asarray(inp["candidates"], np.float64), dict(human=human, previous=previous)
