"""NAVSIM v1.1 PDM score (stub: interface contract; implementation follows in issue 2)."""
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

# NAVSIM's object type names (navsim_scenario_utils.annotations_to_detection_tracks), minus "ego".
OBJECT_TYPES = ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object")
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")
DRIVABLE_TYPES = ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA", "DRIVABLE_AREA")


@dataclass
class MetricCache:
    """One scene's evaluator inputs, in the scene's current rear-axle frame (x forward, y left, CCW heading)."""
    ego: np.ndarray                      # (7,) x, y, heading, vx, vy, ax, ay (rear axle; vel/acc in body frame)
    obj_tokens: List[str]                # (M,) track tokens
    obj_types: List[str]                 # (M,) names from OBJECT_TYPES
    obj_boxes: np.ndarray                # (M, 11, 7) keyframes at 0..5 s, 2 Hz: x, y, heading, length, width, vx, vy
    obj_present: np.ndarray              # (M, 11) bool presence per keyframe
    drivable_polygons: List[np.ndarray]  # each (P, 2) exterior ring
    drivable_types: List[str]            # per polygon, from DRIVABLE_TYPES
    lane_polygons: List[np.ndarray]      # LANE and LANE_CONNECTOR polygons, each (P, 2)
    lane_ids: List[str]                  # per lane polygon
    route_lane_ids: List[str]            # on-route lane ids (subset of lane_ids)
    centerline: np.ndarray               # (C, 3) route centerline x, y, heading (about 1 m spacing)
    reference: Optional[np.ndarray] = None   # (8, 3) PDM-Closed poses at 0.5..4.0 s, same frame as candidates
    speed_limit: float = 15.0            # m/s, for PDM-Closed's IDM (NAVSIM fallback_target_velocity 15)
    red_light_polygons: List[np.ndarray] = field(default_factory=list)  # used by PDM-Closed only (v1.1 scoring ignores lights)
    drivable_holes: List[List[np.ndarray]] = field(default_factory=list)  # optional holes per drivable polygon
