"""The procedural driving world that data.py samples scenes from, kept apart so each file reads top to bottom.

    world.build_scene(cfg, np.random.default_rng(seed), token)  -> the parts of one data.Scene (python data.py builds many)

A small lane graph (roads = a reference line with parallel lanes; junctions = a box with lane connectors), ten scenario
families on it, other agents as non-reactive IDM path followers (as in NAVSIM's log replay), a privileged IDM expert
that sees the agents' true futures, three front pinhole cameras and the TransFuser BEV raster; for NAVSIM v2 also
the traffic lights of the lane connectors, the ego's 2 Hz past and (test split) the scene 0.5 s earlier. NAVSIM
conventions (navsim/common/dataclasses.py): local frame at the current rear axle, x forward, y left, heading CCW in
radians; 2 Hz frames.
"""
from dataclasses import dataclass
from math import comb

import cv2
import numpy as np

from scorer import MetricCache

cv2.setNumThreads(1)  # tiny images: threads buy nothing, and a fork after cv2 started its pool can hang (seen)

EGO_L, EGO_W, EGO_FRONT, EGO_CENTER = 5.176, 2.297, 4.049, 1.461   # Pacifica (nuPlan get_pacifica_parameters)
DT, T0, T1 = 0.25, -2.0, 5.0                              # simulation step and span (s); t = 0 is the current frame
TT = np.round(np.arange(T0, T1 + 1e-9, DT), 3)
I0, K = int(round(-T0 / DT)), int(round(0.5 / DT))        # index of t = 0; steps per 2 Hz frame


# ----------------------------------------------------------------------------------------------------------------
# Geometry: polylines (P, 3) = x, y, heading at ~1 m spacing
def resample(xy, step=1.0):
    xy = np.asarray(xy, float)[:, :2]
    d = np.r_[0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
    s = np.arange(0, d[-1] + 1e-6, step)
    x, y = np.interp(s, d, xy[:, 0]), np.interp(s, d, xy[:, 1])
    return np.stack([x, y, np.arctan2(np.gradient(y), np.gradient(x))], 1)


def turtle(start, segments):
    """Polyline from (length, curvature) segments: straight roads, arcs, S-bends all share one builder."""
    x, y, h = start
    out = [np.array([[x, y]])]
    for L, k in segments:
        s = np.arange(1, int(np.ceil(L)) + 1) * (L / np.ceil(L))
        if abs(k) < 1e-9:
            px, py = x + s * np.cos(h), y + s * np.sin(h)
        else:
            px, py = x + (np.sin(h + k * s) - np.sin(h)) / k, y - (np.cos(h + k * s) - np.cos(h)) / k
        out.append(np.stack([px, py], 1))
        x, y, h = px[-1], py[-1], h + k * L
    return resample(np.concatenate(out))


def offset(path, d):
    """Points offset by d (scalar or per point) along the left normal."""
    return path[:, :2] + np.asarray(d, float).reshape(-1, 1) * np.stack([-np.sin(path[:, 2]), np.cos(path[:, 2])], 1)


def extend(path, before, after):
    """Straight extensions at both ends (agents keep driving past the mapped area)."""
    a = path[0, :2] - np.arange(before, 0, -1)[:, None] * [np.cos(path[0, 2]), np.sin(path[0, 2])]
    b = path[-1, :2] + np.arange(1, after + 1)[:, None] * [np.cos(path[-1, 2]), np.sin(path[-1, 2])]
    return resample(np.concatenate([a, path[:, :2], b]))


def simplify(poly, eps=0.02):
    return cv2.approxPolyDP(poly.astype(np.float32).reshape(-1, 1, 2), eps, True).reshape(-1, 2).astype(float)


def box_corners(x, y, h, l, w):
    """(..., 4, 2) corners FL, RL, RR, FR of boxes centred at x, y."""
    c, s = np.cos(h)[..., None], np.sin(h)[..., None]
    dx, dy = np.array([1, -1, -1, 1]) * np.asarray(l)[..., None] / 2, np.array([1, 1, -1, -1]) * np.asarray(w)[..., None] / 2
    return np.stack([x[..., None] + c * dx - s * dy, y[..., None] + s * dx + c * dy], -1)


def to_local(xyh, pose):
    """World poses (..., 2|3) into the frame of pose (x, y, heading)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = xyh[..., 0] - pose[0], xyh[..., 1] - pose[1]
    out = [c * dx + s * dy, -s * dx + c * dy]
    if xyh.shape[-1] > 2:
        out.append(np.arctan2(np.sin(xyh[..., 2] - pose[2]), np.cos(xyh[..., 2] - pose[2])))
    return np.stack(out, -1)


# ----------------------------------------------------------------------------------------------------------------
# Map: one lane-graph representation for straight roads, curves and junctions
ASPHALT, SHOULDER, WALK, GRASS, SKY = (92, 92, 96), (110, 108, 104), (178, 170, 160), (88, 118, 70), (150, 190, 230)
WHITE, YELLOW = (235, 235, 235), (230, 190, 40)


class Map:
    def __init__(self):
        self.lanes = {}        # id -> dict(pts (P,3) travel direction, w, kind LANE|LANE_CONNECTOR, group[, light])
        self.drivable = []     # (polygon, ROADBLOCK|INTERSECTION)
        self.walkways = []     # polygons
        self.ground = []       # (polygon, rgb) drawn in order for the cameras
        self.lights = []       # dict(xy, h (facing direction of travel), group, red)

    def strip(self, ref, dl, dr, color=None, kind=None, every=2, chunk=5, dash=None):
        """Polygon between offsets dl > dr of ref; chunked for rendering, simplified for the metric cache."""
        L, R = offset(ref, dl), offset(ref, dr)
        if kind is not None:
            self.drivable.append((simplify(np.concatenate([L, R[::-1]])), kind))
        if color is not None:
            idx = np.arange(0, len(ref), every)
            for a in range(0, len(idx) - 1, chunk):
                i = idx[a:a + chunk + 1]
                if dash is None or (a // chunk) % dash[1] < dash[0]:
                    self.ground.append((np.concatenate([L[i], R[i][::-1]]), color))
        return np.concatenate([L, R[::-1]])

    def road(self, name, ref, nf, nb, w):
        """nf lanes along ref (right side), nb lanes against it (left side), 0.5 m shoulder, walkways."""
        el, er = nb * w, -nf * w
        self.walkways += [simplify(self.strip(ref, el + 3.5, el + 1.0, WALK)), simplify(self.strip(ref, er - 1.0, er - 3.5, WALK))]
        self.strip(extend(ref, 1, 1), el + 0.5, er - 0.5, SHOULDER, "ROADBLOCK")
        self.strip(ref, el, er, ASPHALT)
        for i in range(nf):
            self.lanes[f"{name}_f{i}"] = dict(pts=resample(offset(ref, -(i + 0.5) * w)), w=w, kind="LANE", group=f"{name}_f")
        for i in range(nb):
            p = offset(ref, (i + 0.5) * w)[::-1]
            self.lanes[f"{name}_b{i}"] = dict(pts=resample(p), w=w, kind="LANE", group=f"{name}_b")
        for d in [-i * w for i in range(1, nf)] + [i * w for i in range(1, nb)]:
            self.strip(ref, d + 0.08, d - 0.08, WHITE, dash=(1, 2), chunk=2, every=2)
        if nf and nb:
            self.strip(ref, 0.12, -0.12, YELLOW)
        self.strip(ref, el - 0.1, el - 0.25, WHITE)                         # edge lines
        self.strip(ref, er + 0.25, er + 0.1, WHITE)


def junction(M, arms, n_ew, n_ns, w, r, skew, length=150.0):
    """Signalised junction: arms (subset of 'ENWS'; W is the ego's approach) leave a convex INTERSECTION polygon at
    skew[a] rad off the compass directions; the E-W road has n_ew lanes per direction, the N-S road n_ns."""
    ang = {a: h + skew.get(a, 0.0) for a, h in dict(E=0.0, N=np.pi / 2, W=np.pi, S=-np.pi / 2).items()}
    corners = []
    for a in arms:       # arm reference lines point outwards from the junction edge
        u = np.array([np.cos(ang[a]), np.sin(ang[a])])
        n, cross = (n_ew, n_ns) if a in "EW" else (n_ns, n_ew)
        R = (cross * w + 0.5) * 1.2 + r
        M.road(a, turtle((*(u * R), ang[a]), [(length, 0.0)]), n, n, w)
        corners += [u * R + s * (n * w + 0.5) * np.array([-u[1], u[0]]) for s in (-1, 1)]
        stop = M.lanes[f"{a}_b0"]["pts"][-1]
        M.strip(resample([offset(stop[None], 0.5 * w)[0], offset(stop[None], (0.5 - n) * w)[0]]), 0.0, -0.4, WHITE, chunk=50)
        M.lights.append(dict(xy=offset(np.r_[-u * (R + 1.0), ang[a]][None], n * w / 2)[0], h=ang[a] + np.pi, group=a))
    hull = cv2.convexHull(np.array(corners, np.float32)).reshape(-1, 2).astype(float)
    rad = hull - hull.mean(0)
    hull += 1.5 * rad / np.linalg.norm(rad, axis=1, keepdims=True)          # paved corners beyond the arm edges
    M.drivable.append((hull, "INTERSECTION"))
    M.ground.append((hull.copy(), ASPHALT))
    for a in arms:
        for b in arms:
            if a == b:
                continue
            turn = np.angle(np.exp(1j * (ang[b] - ang[a] - np.pi)))      # ~0 straight, ~+pi/2 left, ~-pi/2 right
            n_in, n_out = (n_ew if a in "EW" else n_ns), (n_ew if b in "EW" else n_ns)
            pairs = [(i, i) for i in range(min(n_in, n_out))] if abs(turn) < 0.6 else [(0, 0)] if turn > 0 else [(n_in - 1, n_out - 1)]
            for i, j in pairs:
                p0, p3 = M.lanes[f"{a}_b{i}"]["pts"][-1], M.lanes[f"{b}_f{j}"]["pts"][0]
                # quintic Bezier with three collinear control points at each end: zero curvature where it meets the lanes
                c = np.hypot(*(p3[:2] - p0[:2])) * (0.2 if abs(turn) < 0.6 else 0.22)
                d0, d3 = np.r_[np.cos(p0[2]), np.sin(p0[2])], np.r_[np.cos(p3[2]), np.sin(p3[2])]
                P = [p0[:2], p0[:2] + c * d0, p0[:2] + 2 * c * d0, p3[:2] - 2 * c * d3, p3[:2] - c * d3, p3[:2]]
                tb = np.linspace(0, 1, 80)[:, None]
                curve = sum(comb(5, m) * (1 - tb) ** (5 - m) * tb ** m * P[m] for m in range(6))
                M.lanes[f"c_{a}{i}_{b}{j}"] = dict(pts=resample(curve), w=w, kind="LANE_CONNECTOR", group=f"c_{a}_{b}",
                                                   light=a)                 # the signal of its arm controls it


def route(M, lane_ids):
    """Concatenated lane centerlines (P, 3) at 1 m."""
    return resample(np.concatenate([M.lanes[i]["pts"][:, :2] for i in lane_ids]))


def lane_polygon(lane):
    return simplify(np.concatenate([offset(lane["pts"], lane["w"] / 2), offset(lane["pts"], -lane["w"] / 2)[::-1]]))


# ----------------------------------------------------------------------------------------------------------------
# Agents: non-reactive IDM path followers (they never see the ego, as in NAVSIM's log replay)
EXT = 60                                                  # paths are extended 60 m backwards and 300 m forwards
PALETTE = [(220, 220, 220), (40, 40, 45), (150, 150, 155), (30, 60, 140), (150, 30, 30), (200, 200, 190), (60, 100, 60)]


@dataclass
class Ent:
    kind: str                    # OBJECT_TYPES name
    path: np.ndarray             # (P, 3) path of the box centre at 1 m (a single pose for static objects)
    s: float = EXT               # arc length along path at t = T0
    v: float = 0.0               # speed at T0 (m/s)
    l: float = 4.6
    w: float = 1.9
    h: float = 1.6
    v_des: float = 10.0          # IDM desired speed
    T: float = 1.5               # IDM time headway
    a_max: float = 1.5
    b: float = 2.0
    go_at: float = -np.inf       # stands still before this time (queues that start, pedestrians that step out)
    brake_at: float = np.inf     # scripted hard braking to a stop (braking leads)
    brake: float = 0.0
    red_s: float = np.inf        # arc length of a red stop line on its path
    walk: bool = False           # constant speed after go_at, no IDM (pedestrians)
    moving: bool = True
    blocker: bool = False        # blocks a lane for good (the expert changes lane around it)
    color: tuple = (200, 200, 200)


def car(rng, path, s, v, v_des, **kw):
    big = rng.random() < 0.08
    l, w, h = (rng.uniform(9, 12), 2.5, 3.0) if big else (rng.uniform(4.2, 5.2), rng.uniform(1.8, 2.0), rng.uniform(1.45, 1.8))
    return Ent("vehicle", path, s, v, l, w, h, v_des, T=rng.uniform(1.0, 1.8), color=PALETTE[rng.integers(len(PALETTE))], **kw)


def speed_cap(path, a_lat=2.0, b=1.5, win=60):
    """Curvature speed limit with look-ahead: min over s' >= s of sqrt(vcap(s')^2 + 2 b (s' - s))."""
    k = np.abs(np.gradient(np.unwrap(path[:, 2])))
    k = np.convolve(k, np.ones(5) / 5, "same")
    vcap = np.sqrt(a_lat / np.maximum(k, 1e-4))
    pad = np.r_[vcap, np.full(win, vcap[-1])]
    view = np.lib.stride_tricks.sliding_window_view(pad, win)[: len(vcap)]
    return np.sqrt(view ** 2 + 2 * b * np.arange(win)).min(1)


def idm(paths, vcaps, s, v, front, half_w, prm, obj, me=None, a_min=-8.0, win=100):
    """IDM acceleration of A path followers w.r.t. objects projected onto their paths (and red stop lines).
    paths (A, L, 3) padded; obj: dict of (M,) arrays x, y, h, l, w, v, tau (look-ahead time of that sample)."""
    A, L = paths.shape[:2]
    i0 = np.clip(np.floor(s).astype(int), 0, L - 1)
    wi = np.clip(i0[:, None] + np.arange(win), 0, L - 1)                               # (A, win)
    P = paths[np.arange(A)[:, None], wi]                                               # (A, win, 3)
    d2 = (P[:, None, :, 0] - obj["x"][None, :, None]) ** 2 + (P[:, None, :, 1] - obj["y"][None, :, None]) ** 2
    q = d2.argmin(-1)                                                                  # (A, M)
    pp = P[np.arange(A)[:, None], q]                                                   # (A, M, 3)
    dx, dy = obj["x"][None] - pp[..., 0], obj["y"][None] - pp[..., 1]
    c, sn = np.cos(pp[..., 2]), np.sin(pp[..., 2])
    lat, lon = -sn * dx + c * dy, c * dx + sn * dy
    dh = obj["h"][None] - pp[..., 2]
    ch, sh = np.abs(np.cos(dh)), np.abs(np.sin(dh))
    vl = np.maximum(obj["v"][None] * np.cos(dh), 0.0)
    sj = wi[np.arange(A)[:, None], q] + lon - vl * obj["tau"][None]                    # where it would be now
    gap = sj - s[:, None] - front[:, None] - 0.5 * (obj["l"][None] * ch + obj["w"][None] * sh)
    ok = (np.abs(lat) < half_w[:, None] + 0.5 * (obj["w"][None] * ch + obj["l"][None] * sh) + 0.3)
    ok &= (q < win - 1) & (sj > s[:, None])
    if me is not None:
        ok &= obj["id"][None] != me[:, None]
    rs = prm["red_s"][:, None] - s[:, None] - front[:, None]                           # red stop line as a wall
    gap, vl = np.concatenate([gap, rs], 1), np.concatenate([vl, np.zeros((A, 1))], 1)
    ok = np.concatenate([ok, rs > -0.5], 1)
    v0 = np.minimum(prm["v_des"], vcaps[np.arange(A), i0])
    root = 2 * np.sqrt(prm["a_max"] * prm["b"])
    sstar = 2.0 + np.maximum(0.0, v[:, None] * prm["T"][:, None] + v[:, None] * (v[:, None] - vl) / root[:, None])
    inter = np.where(ok, (sstar / np.maximum(gap, 0.1)) ** 2, 0.0).max(1)
    a = prm["a_max"] * (1 - (v / np.maximum(v0, 0.1)) ** 4 - inter)
    return np.maximum(a, a_min)


def simulate(ents):
    """Roll the moving entities from T0 to T1: centres (A, T, 3), speeds (A, T)."""
    A, nT = len(ents), len(TT)
    X, V = np.zeros((A, nT, 3)), np.zeros((A, nT))
    mov = [i for i, e in enumerate(ents) if e.moving]
    for i, e in enumerate(ents):
        if not e.moving:
            X[i] = e.path[0]
    if not mov:
        return X, V
    L = max(len(ents[i].path) for i in mov)
    paths = np.stack([np.concatenate([ents[i].path, np.repeat(ents[i].path[-1:], L - len(ents[i].path), 0)]) for i in mov])
    vcaps = np.stack([np.r_[speed_cap(ents[i].path), np.full(L - len(ents[i].path), 1e3)] for i in mov])
    prm = {k: np.array([getattr(ents[i], k) for i in mov], float) for k in ("v_des", "T", "a_max", "b", "red_s", "go_at", "brake_at", "brake")}
    walk = np.array([ents[i].walk for i in mov])
    front = np.array([ents[i].l / 2 for i in mov])
    half_w = np.array([ents[i].w / 2 for i in mov])
    s, v = np.array([ents[i].s for i in mov]), np.array([ents[i].v for i in mov])
    static = dict(l=np.array([e.l for e in ents]), w=np.array([e.w for e in ents]), tau=np.zeros(A), id=np.arange(A))
    for k, t in enumerate(TT):
        idx = np.clip(s, 0, L - 1.001)
        i0 = idx.astype(int)
        f = (idx - i0)[:, None]
        pose = paths[np.arange(len(mov)), i0] * (1 - f) + paths[np.arange(len(mov)), i0 + 1] * f
        pose[:, 2] = paths[np.arange(len(mov)), np.rint(idx).astype(int), 2]
        X[mov, k], V[mov, k] = pose, v
        obj = dict(static, x=X[:, k, 0], y=X[:, k, 1], h=X[:, k, 2], v=V[:, k])
        a = idm(paths, vcaps, s, v, front, half_w, prm, obj, me=np.array(mov))
        a = np.where(t >= prm["brake_at"], -prm["brake"], a)
        hold = t < prm["go_at"]
        vn = np.where(walk, prm["v_des"], np.maximum(v + a * DT, 0.0))
        vn = np.where(hold, 0.0, vn)
        s, v = s + 0.5 * (v + vn) * DT * ~hold, vn
    return X, V


# ----------------------------------------------------------------------------------------------------------------
# Sensors: three front pinhole cameras (L0 | F0 | R0 as TransFuser stitches them) and the TransFuser BEV raster
CAM_YAW = (np.deg2rad(55.0), 0.0, np.deg2rad(-55.0))     # nuPlan CAM_L0, CAM_F0, CAM_R0 (approximate)
CAM_XYZ = np.array([1.5, 0.0, 1.6])                      # m, in the rear-axle frame
FACES = ((0, 3, 7, 4), (1, 2, 6, 5), (0, 1, 5, 4), (3, 2, 6, 7), (4, 5, 6, 7))   # front, rear, left, right, top
NEAR = 0.5


def clip_near(pc):
    """Sutherland-Hodgman clip of a camera-frame polygon (P, 3) against z >= NEAR."""
    out = []
    for a, b in zip(pc, np.roll(pc, -1, 0)):
        if a[2] >= NEAR:
            out.append(a)
        if (a[2] >= NEAR) != (b[2] >= NEAR):
            out.append(a + (b - a) * (NEAR - a[2]) / (b[2] - a[2]))
    return np.array(out)


def render_cameras(ground, objects, hw):
    """ground: [(polygon (P,2), rgb)] in draw order; objects: [(x, y, h, l, w, z0, z1, rgb, front_rgb)] boxes drawn
    far to near (painter's order), each showing only its camera-facing faces."""
    H, W = hw
    wf = int(round(W * 1920 / 4096))                      # F0 full width, L0/R0 cropped to 1088 of 1920 columns
    ws = (W - wf) // 2
    fx, fy = 1545.0 * W / 4096, 1545.0 * H / 1024           # nuPlan focal length ~1545 px at 1920 x 1080
    G = np.concatenate([g for g, _ in ground] + [np.zeros((0, 2))])
    polys, colors, sizes = [np.concatenate([G, np.zeros((len(G), 1))], 1)], [c for _, c in ground], [len(g) for g, _ in ground]
    for x, y, h, l, w, z0, z1, color, front in sorted(objects, key=lambda o: -np.hypot(o[0] - CAM_XYZ[0], o[1] - CAM_XYZ[1])):
        xy = box_corners(np.array(x), np.array(y), np.array(h), l, w)
        P = np.concatenate([np.c_[xy, np.full(4, z0)], np.c_[xy, np.full(4, z1)]])
        c, s = np.cos(h), np.sin(h)
        for f, (face, n) in enumerate(zip(FACES, [(c, s, 0), (-c, -s, 0), (-s, c, 0), (s, -c, 0), (0, 0, 1)])):
            if np.dot(n, P[list(face)].mean(0) - CAM_XYZ) < 0:                 # faces the (shared) camera centre
                shade = 1.0 if f == 4 else 0.62 + 0.25 * abs(n[0])
                polys.append(P[list(face)])
                sizes.append(4)
                colors.append(front if (f == 0 and front is not None) else tuple(int(ch * shade) for ch in color))
    starts = np.cumsum([0] + sizes)
    V = np.concatenate(polys + [np.zeros((1, 3))]) - CAM_XYZ
    strips = []
    for yaw, wc in zip(CAM_YAW, (ws, wf, W - ws - wf)):
        img = np.empty((H, wc, 3), np.uint8)
        img[: H // 2], img[H // 2:] = SKY, GRASS
        c, s, tan = np.cos(yaw), np.sin(yaw), (wc / 2) / fx * 1.2
        pc = np.stack([s * V[:, 0] - c * V[:, 1], -V[:, 2], c * V[:, 0] + s * V[:, 1]], 1)   # right, down, forward
        z, x = pc[:, 2], pc[:, 0]

        def red(f, v):                                                       # f over each face's vertices
            return f.reduceat(v, starts[:-1])
        vis = (red(np.maximum, z) > NEAR) & (red(np.minimum, z) < 150)                     # in front, not too far,
        vis &= ~red(np.minimum, x > z * tan + 1).astype(bool) & ~red(np.minimum, -x > z * tan + 1).astype(bool)  # in view
        for i in np.flatnonzero(vis) if sizes else []:
            q = pc[starts[i]:starts[i + 1]]
            q = clip_near(q) if q[:, 2].min() < NEAR else q
            uv = np.stack([wc / 2 + fx * q[:, 0] / q[:, 2], H / 2 + fy * q[:, 1] / q[:, 2]], 1)
            cv2.fillPoly(img, [np.round(np.clip(uv, -4 * W, 4 * W) * 16).astype(np.int32)], colors[i], cv2.LINE_AA, shift=4)
        strips.append(img)
    return np.concatenate(strips, 1)


def render_bev(lanes, inters, walks, centers, boxes, types, hw, res):
    """TransFuser BEV semantics over the forward half: row = x / res, col = y / res + W / 2 (left = larger col)."""
    Hb, Wb = hw
    img = np.zeros((Hb, Wb), np.uint8)

    def px(p):                                                               # metres -> pixels, 3 fraction bits
        return np.round(np.stack([p[:, 1] / res + Wb / 2, p[:, 0] / res], 1) * 8).astype(np.int32)

    for polys, cls in ((lanes + inters, 1), (walks, 2)):
        for p in polys:
            cv2.fillPoly(img, [px(p)], cls, shift=3)
    cv2.polylines(img, [px(c) for c in centers], False, 3, 1, shift=3)
    for cls, names in ((4, ("traffic_cone", "barrier", "czone_sign", "generic_object")), (5, ("vehicle",)), (6, ("pedestrian",))):
        for b, t in zip(boxes, types):
            if t in names:
                cv2.fillPoly(img, [px(box_corners(b[0], b[1], b[2], b[3], b[4]))], cls, shift=3)
    return img


# ----------------------------------------------------------------------------------------------------------------
# Scenario families. Each returns a world: map, ego route and driver, agents, lights, speed limit.
def lane_path(M, ids):
    return extend(route(M, ids), EXT, 300)


def walkers(rng, M, n):
    out = []
    for _ in range(n):
        wk = M.walkways[rng.integers(len(M.walkways))]
        side = wk[: len(wk) // 2] if rng.random() < 0.5 else wk[len(wk) // 2:]
        p = extend(resample(side), 0, 50)
        out.append(Ent("pedestrian", p, rng.uniform(0, max(1, len(p) - 60)), 1.3, 0.6, 0.6, 1.75, rng.uniform(0.9, 1.6), walk=True))
    return out


def queue(rng, path, s_tail, n, v_des, go_at=np.inf):
    """n stopped cars, the last one's rear at s_tail; the head car starts at go_at (never, by default)."""
    ents, s = [], s_tail
    for q in range(n):
        e = car(rng, path, 0.0, 0.0, v_des, go_at=go_at if q == n - 1 else -np.inf)
        e.s = s + e.l / 2
        ents.append(e)
        s += e.l + rng.uniform(2.0, 3.5)
    return ents


def crossing(rng, q, a, b, d_hit, t_hit):
    """A pedestrian crossing the road at pose q from lateral offset a to b, at offset d_hit at time t_hit."""
    p, vp = extend(resample([offset(q[None], a)[0], offset(q[None], b)[0]]), 5, 30), rng.uniform(1.0, 1.8)
    go = t_hit - abs(d_hit - a) / vp
    return Ent("pedestrian", p, 5 + max(0.0, T0 - go) * vp, 0, 0.6, 0.6, 1.75, vp, walk=True, go_at=max(go, T0), color=(190, 50, 170))


def road_world(rng, fam):
    """cruise, curve, lead_brake, queue, obstacle, pedestrian, cut_in on one straight or curved multi-lane road
    (highway variant: 2-3 lanes, 22-31 m/s) with background traffic in every lane and walkers."""
    highway = fam in ("cruise", "cut_in", "lead_brake") and rng.random() < 0.4
    limit = rng.uniform(22, 31) if highway else rng.uniform(8, 16)
    nf = int(rng.integers(2, 4)) if highway or fam == "cut_in" else int(rng.integers(1, 3))
    nb = 0 if highway else int(rng.integers(1, 3))
    w, k = rng.uniform(3.3, 3.8), int(rng.integers(nf))
    v0 = limit * rng.uniform(0.5, 1.0)
    s_sp = 40.0                                               # ego arc position (m from the road start) at T0
    segs = [(330.0, 0.0)]
    if fam == "curve" or (not highway and rng.random() < 0.35) or (highway and rng.random() < 0.3):
        R = rng.uniform(300, 700) if highway else rng.uniform(35, 150)
        c0 = max(5.0, s_sp + 2 * v0 + (rng.uniform(-40, 12) if fam == "curve" else rng.uniform(-45, 35)))
        arc = min(rng.uniform(0.3, 1.6) * R, 330 - c0 - 80)
        segs = [(c0, 0.0), (arc, rng.choice([-1, 1]) / R), (330 - c0 - arc, 0.0)]
    M = Map()
    ref = turtle((0.0, 0.0, 0.0), segs)
    M.road("R", ref, nf, nb, w)
    ego_ids, ents, adj = [f"R_f{k}"], [], [d for d, j in ((w, k - 1), (-w, k + 1)) if 0 <= j < nf]

    def lane(i, rev=False):
        return lane_path(M, [f"R_{'b' if rev else 'f'}{i}"])

    def flow():                                                              # a background car's desired speed
        return limit * rng.uniform(0.6, 1.0)

    # background traffic: other same-direction lanes, oncoming lanes, leads in the ego lane, walkers
    for j in range(nf):
        for s in (s_sp + np.cumsum(rng.uniform(14, 45, rng.integers(0, 4))) - 40 if j != k else []):
            ents.append(car(rng, lane(j), EXT + s, flow(), flow()))
    for j in range(nb):
        for s in np.cumsum(rng.uniform(15, 60, rng.integers(0, 5))):
            ents.append(car(rng, lane(j, True), EXT + len(ref) - 1 - (s_sp + s), flow(), flow()))
    if fam in ("cruise", "curve", "cut_in") and rng.random() < 0.6:
        vl = flow()
        ents.append(car(rng, lane(k), EXT + s_sp + rng.uniform(12, 60) + v0, vl, vl))
    if fam == "lead_brake":
        vl = v0 * rng.uniform(0.9, 1.1)
        ents.append(car(rng, lane(k), EXT + s_sp + EGO_FRONT + 3 + vl * rng.uniform(1.0, 2.2), vl, vl,
                        brake_at=rng.uniform(-1.0, 2.0), brake=rng.uniform(3.0, 6.0)))
    if fam == "queue":
        standstill = rng.random() < 0.4
        v0 = 0.0 if standstill else v0
        D = EGO_FRONT + rng.uniform(2.5, 5) if standstill else v0 ** 2 / 5 + 10 + rng.uniform(0, 2.5 * v0 + 10)
        ents += queue(rng, lane(k), EXT + s_sp + D, int(rng.integers(2, 6)), limit, go_at=rng.uniform(-1.5, 2.0) if standstill else np.inf)
        for j in (k - 1, k + 1):
            if 0 <= j < nf and rng.random() < 0.5:
                ents += queue(rng, lane(j), EXT + s_sp + rng.uniform(10, 70), int(rng.integers(1, 4)), limit)
    if fam == "obstacle":
        free = nf > 1 and rng.random() < 0.6
        D = rng.uniform(max(25, v0 ** 2 / 5 + 15), 75)
        p = lane(k)[int(EXT + s_sp + D)]
        kind = rng.choice(["cones", "barrier", "parked"])
        if kind == "parked":
            ents.append(Ent("vehicle", p[None], 0, 0, 4.7, 1.9, 1.6, moving=False, blocker=True, color=PALETTE[rng.integers(7)]))
        else:
            for c in range(5 if kind == "cones" else 2):
                q = lane(k)[int(EXT + s_sp + D + (3 * c if kind == "cones" else 0))]
                lat = (-w / 2 + 0.4 + c * (w - 0.8) / 4) if kind == "cones" else (c - 0.5) * 1.8
                pose = np.r_[offset(q[None], lat)[0], q[2] + (0 if kind == "cones" else np.pi / 2 * 0)]
                ents.append(Ent("traffic_cone" if kind == "cones" else "barrier", pose[None], 0, 0, *((0.4, 0.4, 0.7) if kind == "cones" else (0.4, 1.8, 1.0)),
                                moving=False, blocker=True, color=(255, 120, 0) if kind == "cones" else (220, 50, 40)))
        for j in (k - 1, k + 1):
            if 0 <= j < nf and not free:
                s_list = s_sp + rng.uniform(-30, -10) + np.cumsum(rng.uniform(14, 22, 7))
                vq = rng.uniform(2, 7)
                ents += [car(rng, lane(j), EXT + s, vq, vq) for s in s_list]
            elif 0 <= j < nf:
                ents = [e for e in ents if np.hypot(*(e.path[int(e.s)][:2] - p[:2])) > 130]
    if fam == "pedestrian":
        D = rng.uniform(max(20, v0 ** 2 / 5 + 12), 65)
        ab = (-nf * w - 2.2, nb * w + 2.2)
        ents.append(crossing(rng, ref[int(min(len(ref) - 1, s_sp + D))], *(ab if rng.random() < 0.5 else ab[::-1]),
                             -(k + 0.5) * w, (D - EGO_FRONT) / max(v0, 1.0) + rng.uniform(-1.5, 1.0) + T0))
    if fam == "cut_in":
        j = k + (1 if k + 1 < nf and (k == 0 or rng.random() < 0.5) else -1)
        vc, tc, dur = v0 * rng.uniform(0.6, 0.9), rng.uniform(-0.5, 1.5), rng.uniform(2.5, 4.0)
        base = lane(j)
        s_c0 = EXT + s_sp + EGO_FRONT + rng.uniform(5, 12) + 2.3 + (v0 - vc) * 2
        sa = s_c0 + vc * (tc - T0)
        u = np.clip((np.arange(len(base)) - sa) / (vc * dur + 1), 0, 1)
        ents.append(car(rng, resample(offset(base, (j - k) * w * (3 * u ** 2 - 2 * u ** 3))), s_c0, vc, vc))
    ents += walkers(rng, M, int(rng.integers(0, 4)))
    return M, dict(ids=ego_ids, s=EXT + s_sp, v=v0, adj=adj, red_s=np.inf), ents, limit, False


def junction_world(rng, fam):
    """junction (4-way, green), t_junction, red_light: the ego approaches from W on a left/straight/right route;
    the green axis flows straight through, the red axis queues at its stop lines."""
    arms = "ENWS" if fam != "t_junction" else "ENWS".replace(str(rng.choice(list("ENS"), p=[0.5, 0.25, 0.25])), "")
    n_ew, n_ns, w = int(rng.integers(1, 3)), int(rng.integers(1, 3)), rng.uniform(3.2, 3.7)
    skew = {a: rng.uniform(-0.1 if a == "S" else -0.3, 0.3) * (rng.random() < 0.7) for a in "ENS"}   # no hairpin rights
    M = Map()
    junction(M, arms, n_ew, n_ns, w, rng.uniform(6, 10), skew)
    red = fam == "red_light" or (fam == "t_junction" and rng.random() < 0.3)
    for L in M.lights:
        L["red"] = (L["group"] in "EW") == red
    opts = [a for a in "ENS" if a in arms]                 # route: E straight, N left, S right
    p = np.array([dict(E=0.12, N=0.46, S=0.42)[a] for a in opts])
    b = str(rng.choice(opts, p=p / p.sum()))
    i, j = {"E": (int(rng.integers(n_ew)),) * 2, "N": (0, 0), "S": (n_ew - 1, n_ns - 1)}[b]
    ids = [f"W_b{i}", f"c_W{i}_{b}{j}", f"{b}_f{j}"]
    limit = rng.uniform(9, 15)
    L_in = len(M.lanes[f"W_b{i}"]["pts"]) - 1                # arc length of the stop line on every inbound path
    v0 = limit * rng.uniform(0.4, 1.0)
    if red:
        v0 = 0.0 if rng.random() < 0.15 else v0             # the event falls inside the 4 s horizon
        v0 = v0 if b == "E" else v0 * 0.7
        D = EGO_FRONT + rng.uniform(2, 4) if v0 == 0 else 1.6 * v0 + v0 ** 2 / 4.4 + rng.uniform(3, 12)
    else:
        v0 = v0 if b == "E" else rng.uniform(2.5, 7.0)
        D = {"E": rng.uniform(-10, 50), "N": rng.uniform(-10, 5), "S": rng.uniform(-8, 8)}[b] + 1.5 * v0
    ents = []

    def flow():                                                              # a background car's desired speed
        return limit * rng.uniform(0.6, 1.0)

    def through(a, i, s_list, v, red_arm):           # cars going straight from arm a, lane i (s: m before the line)
        o = {"E": "W", "W": "E", "N": "S", "S": "N"}[a]
        if o not in arms:
            return []
        p = lane_path(M, [f"{a}_b{i}", f"c_{a}{i}_{o}{i}", f"{o}_f{i}"])
        rs = EXT + L_in_a(a, i) - 1.0 if red_arm else np.inf
        return [car(rng, p, EXT + L_in_a(a, i) - s, v if not red_arm or s > 25 else 0.0, limit, red_s=rs) for s in s_list]

    def L_in_a(a, i):                                                        # length of arm a's incoming lane i
        return len(M.lanes[f"{a}_b{i}"]["pts"]) - 1

    for a in arms.replace("W", ""):
        n = n_ew if a in "EW" else n_ns
        red_arm = (a in "EW") == red
        for q in range(n):
            gaps = rng.uniform(9, 30, rng.integers(0, 4)) if red_arm else rng.uniform(9, 18, rng.integers(3, 7))
            start = rng.uniform(3, 12) if red_arm else rng.uniform(-20, 10)
            ents += through(a, q, start + np.r_[0, np.cumsum(gaps)][: len(gaps)], flow(), red_arm)
    if rng.random() < 0.5 and D > 15:                       # a car ahead of the ego on the same movement
        ents.append(car(rng, lane_path(M, ids), EXT + L_in - D + EGO_FRONT + 4 + v0 * rng.uniform(1.0, 1.8), v0,
                        limit, red_s=EXT + L_in - 1.0 if red else np.inf))
    if not red and rng.random() < 0.4:                      # a pedestrian crossing the exit arm
        n_out = n_ew if b in "EW" else n_ns
        s_q = L_in + len(M.lanes[ids[1]]["pts"]) + 2.0
        q = route(M, ids)[int(s_q)]
        ents.append(crossing(rng, q, *(np.array([-1, 1]) * (n_out * w + 2.2) + (j + 0.5) * w)[:: rng.choice([-1, 1])], 0.0,
                             (s_q - (L_in - D)) / max(0.7 * v0, 3.0) + rng.uniform(-1.5, 1.0) + T0))
    ents += walkers(rng, M, int(rng.integers(0, 4)))
    ego = dict(ids=ids, s=EXT + L_in - D, v=v0, lat=(0.2, 0.45) if b == "S" else (-0.2, 0.2), adj=[], red_s=EXT + L_in - rng.uniform(0.3, 1.5) if red else np.inf)
    return M, ego, ents, limit, red


FAMILIES = {"cruise": 0.5, "curve": 2.4, "lead_brake": 1.0, "queue": 1.0, "obstacle": 1.0, "pedestrian": 1.0,
            "cut_in": 0.9, "junction": 2.4, "t_junction": 2.4, "red_light": 1.4}          # relative frequencies
# junctions and curves carry the left/right commands: with these weights each is ~19% of scenes in expectation


# ----------------------------------------------------------------------------------------------------------------
# The expert: a privileged IDM driver on its route that sees the agents' true futures (0..3 s ahead)
def drive(path, s, v, prm, X, V, ents, blind=False):
    """Ego rear-axle poses (T, 3), speeds and accelerations along path."""
    vcap = speed_cap(path, a_lat=1.6)[None]
    P, taus = path[None], np.arange(0, 3.01, 0.5)
    pr = {k: np.array([prm[k]], float) for k in ("v_des", "T", "a_max", "b")}
    pr["red_s"] = np.array([np.inf if blind else prm["red_s"]])
    ll, ww = np.array([e.l for e in ents] + [0.0]), np.array([e.w for e in ents] + [0.0])
    EX, EV, EA = np.zeros((len(TT), 3)), np.zeros(len(TT)), np.zeros(len(TT))
    s, v = np.array([s]), np.array([v])
    for k in range(len(TT)):
        i0 = int(min(s[0], len(path) - 2))
        f = s[0] - i0
        EX[k] = path[i0] * (1 - f) + path[i0 + 1] * f
        EX[k, 2] = path[int(round(min(s[0], len(path) - 1))), 2]
        ks = np.minimum(k + np.rint(taus / DT).astype(int), len(TT) - 1)
        if blind or not ents:
            obj = dict(x=np.zeros(1), y=np.full(1, 1e6), h=np.zeros(1), l=np.zeros(1), w=np.zeros(1), v=np.zeros(1), tau=np.zeros(1))
        else:
            obj = dict(x=X[:, ks, 0].ravel(), y=X[:, ks, 1].ravel(), h=X[:, ks, 2].ravel(), v=V[:, ks].ravel(),
                       l=np.repeat(ll[:-1], len(ks)), w=np.repeat(ww[:-1], len(ks)), tau=np.tile((ks - k) * DT, len(ents)))
        a = idm(P, vcap, s, v, np.array([EGO_FRONT]), np.array([EGO_W / 2]), pr, obj, a_min=-4.5, win=120)
        vn = np.maximum(v + a * DT, 0.0)
        EV[k], EA[k] = v[0], (vn - v)[0] / DT
        s, v = s + 0.5 * (v + vn) * DT, vn
    return EX, EV, EA


def project(path, xy):
    """Index (arc length, m) and signed lateral offset of points xy (N, 2) on a 1 m path."""
    q = np.argmin(((path[None, :, :2] - xy[:, None]) ** 2).sum(-1), 1)
    d = xy - path[q, :2]
    return q, -np.sin(path[q, 2]) * d[:, 0] + np.cos(path[q, 2]) * d[:, 1]


def plan_lane_change(path, s0, v0, adj, ents, X):
    """Lateral offset profile (P,) around a blocker in the ego lane if an adjacent lane (offset d in adj) stays free
    of other road users for the whole scene; None if there is no blocker or no free lane (the expert then stops)."""
    blk = [e.path[0, :2] for e in ents if e.blocker]
    if not blk:
        return None
    q, lat = project(path, np.array(blk))
    ahead = (np.abs(lat) < 2.5) & (q > s0)
    if not ahead.any():
        return None
    sb = q[ahead].min() - 15.0
    sa = max(s0 + 3, sb - np.clip(2.5 * v0, 20, 40))
    others = [m for m, e in enumerate(ents) if e.kind != "pedestrian"]
    qs, ls = project(path, X[others][:, ::K, :2].reshape(-1, 2))
    for d in adj if sb - sa >= 15 else []:
        if not ((np.abs(ls - d) < 1.8) & (qs > s0 - 40) & (qs < sb + 55)).any():
            u = np.clip((np.arange(len(path)) - sa) / (sb - sa), 0, 1)
            return d * (3 * u ** 2 - 2 * u ** 3)
    return None


# ----------------------------------------------------------------------------------------------------------------
# One scene: world -> agents -> expert -> NAVSIM sample (status, expert, sensors, metric cache)
def driving_command(centerline, distance=20.0, lateral=2.0):
    """NAVSIM get_driving_command: route centerline 20 m ahead of the ego's projection, y in that pose's frame."""
    d = np.r_[0, np.cumsum(np.hypot(*np.diff(centerline[:, :2], axis=0).T))]
    p0 = d[np.argmin(np.hypot(centerline[:, 0], centerline[:, 1]))]

    def at(s):                                                               # the centerline pose at arc length s
        return np.r_[np.interp(s, d, centerline[:, 0]), np.interp(s, d, centerline[:, 1]),
                     np.interp(s, d, np.unwrap(centerline[:, 2]))]

    y = to_local(at(p0 + distance)[None], at(p0))[0, 1]
    return np.eye(4, dtype=np.float32)[0 if y >= lateral else 2 if y <= -lateral else 1]


def build_scene(cfg, rng, token, expert_only=False, previous=False, past_frame=False):
    """One scene drawn with rng: its parts keyed by the fields of data.Scene (data.build_scene wraps them), so the
    world needs nothing from data.py. cfg: anything with image_hw (None: no cameras), bev_hw, bev_res.
    expert_only: only the expert's future (8, 3) in its rear-axle frame (the anchors' pool: no map polygons,
    sensors, metric cache or expert check). previous: also the same scene seen 0.5 s earlier (key "previous", the
    same parts in the rear-axle frame of t = -0.5 s), for NAVSIM v2's two-frame extended comfort. past_frame: also
    the camera strip and BEV 0.5 s before each returned frame, seen from the ego's pose then (keys "past_camera",
    "past_bev"), a temporal input the paper does not use. Everything after the draws below is computed from the
    simulation, so the previous frame, the past sensors, the lights and the ego's past take nothing from rng and leave
    the rest of the scene as it was."""
    names, p = list(FAMILIES), np.array(list(FAMILIES.values()))
    fam = str(rng.choice(names, p=p / p.sum()))
    M, ego, ents, limit, red = (junction_world if "junction" in fam or fam == "red_light" else road_world)(rng, fam)
    X, V = simulate(ents)
    base = lane_path(M, ego["ids"])
    path = resample(offset(base, rng.uniform(*ego.get("lat", (-0.2, 0.2)))))   # human lateral offset (away from the kerb in right turns)
    lc = plan_lane_change(path, ego["s"], ego["v"], ego["adj"], ents, X)
    if lc is not None:
        path = resample(offset(path, lc))
    prm = dict(v_des=limit * rng.uniform(0.9, 1.05), T=rng.uniform(1.0, 1.6), a_max=rng.uniform(1.3, 2.0),
               b=rng.uniform(2.0, 3.0), red_s=ego["red_s"])                   # human variation
    EX, EV, EA = drive(path, ego["s"], ego["v"], prm, X, V, ents)
    if expert_only:
        return to_local(EX[I0 + K: I0 + 8 * K + 1: K], EX[I0])
    _, EVb, _ = drive(path, ego["s"], ego["v"], prm, X, V, ents, blind=True)
    sim = dict(token=token, M=M, ego=ego, ents=ents, limit=limit, red=red, X=X, V=V, EX=EX, EV=EV, EA=EA, base=base,
               lc=lc)
    out = observe(cfg, sim, I0, token)
    expert = out["expert"]
    dep = np.abs(EV[I0:I0 + 8 * K + 1] - EVb[I0:I0 + 8 * K + 1]).max() > 1.0 or np.abs(expert[:, 1]).max() > 1.0
    out.update(family=fam, sensor_dependent=bool(dep))
    if past_frame:                                  # the sensors one 2 Hz frame earlier, in their own frame
        out["past_camera"], out["past_bev"] = sensors(cfg, sim, I0 - K)
    if previous:                                    # the same world one 2 Hz frame earlier (NAVSIM's previous token)
        out["previous"] = dict(observe(cfg, sim, I0 - K, f"{token}_prev"), family=fam, sensor_dependent=bool(dep))
        if past_frame:
            out["previous"]["past_camera"], out["previous"]["past_bev"] = sensors(cfg, sim, I0 - 2 * K)
    return out


def ego_state(sim, j, pose):
    """The expert's state (7,) at simulation step j, laid out like MetricCache.ego: rear-axle pose in the frame of
    pose, speed, 0, acceleration, lateral acceleration = speed * yaw rate (central difference, one-sided at T0)."""
    EX, EV, EA = sim["EX"], sim["EV"], sim["EA"]
    lo, hi = max(j - 1, 0), min(j + 1, len(TT) - 1)
    yaw_rate = np.angle(np.exp(1j * (EX[hi, 2] - EX[lo, 2]))) / ((hi - lo) * DT)
    return np.r_[to_local(EX[j][None], pose)[0], EV[j], 0.0, EA[j], EV[j] * yaw_rate]


def light_states(M, lanes):
    """The signalised lane connectors: every connector of a junction leaves an arm with a light. Returns their ids,
    polygons (from lanes, in its frame) and red flags (L, 11) per keyframe 0..5 s: a light holds its state for the
    whole scene, and the two axes alternate (cross traffic flows while the ego's light is red)."""
    red = {L["group"]: L["red"] for L in M.lights}
    ids = [i for i, L in M.lanes.items() if L.get("light") in red]
    flags = np.array([[red[M.lanes[i]["light"]]] * 11 for i in ids], bool).reshape(-1, 11)
    return ids, [lanes[i] for i in ids], flags


def sensors(cfg, sim, i):
    """The camera strip (None without image_hw) and the BEV raster at simulation step i, in the ego's rear-axle frame
    at that step: the objects within 100 m at their poses then, the lights, the map."""
    M, ents, X, pose0 = sim["M"], sim["ents"], sim["X"], sim["EX"][i]
    keep = [m for m in range(len(ents)) if np.hypot(*(X[m, i, :2] - pose0[:2])) < 100]
    boxes = np.array([to_local(X[m, i][None], pose0)[0] for m in keep]).reshape(-1, 3)     # (n, 3) x, y, heading
    lanes = [to_local(lane_polygon(L), pose0) for L in M.lanes.values()]
    near = [(g, c) for g, c in M.ground if np.abs(g[0] - pose0[:2]).max() < 160]
    cut = np.cumsum([len(g) for g, _ in near])[:-1]
    ground = list(zip(np.split(to_local(np.concatenate([g for g, _ in near]), pose0), cut), [c for _, c in near]))
    objs = [(b[0], b[1], b[2], ents[m].l, ents[m].w, 0.0, ents[m].h, ents[m].color, None) for b, m in zip(boxes, keep)]
    for L in M.lights:
        x, y = to_local(L["xy"][None], pose0)[0]
        objs.append((x, y, L["h"] + np.pi - pose0[2], 0.5, 1.0, 4.6, 5.8, (40, 40, 40), (255, 30, 30) if L["red"] else (40, 220, 80)))
    camera = render_cameras(ground, objs, cfg.image_hw) if cfg.image_hw else None
    sized = np.c_[boxes, [ents[m].l for m in keep], [ents[m].w for m in keep]].reshape(-1, 5)
    bev = render_bev(lanes, [to_local(p, pose0) for p, t in M.drivable if t == "INTERSECTION"],
                     [to_local(p, pose0) for p in M.walkways], [to_local(L["pts"], pose0) for L in M.lanes.values()],
                     sized, [ents[m].kind for m in keep], cfg.bev_hw, cfg.bev_res)
    return camera, bev


def observe(cfg, sim, i, token):
    """The NAVSIM sample seen at simulation step i (I0: the current frame t = 0), everything in the expert's rear-axle
    frame at that step: ego history and status, the expert's future, the metric cache (objects within 100 m over
    11 keyframes from step i, lights, the ego's 2 Hz past), the camera strip and the BEV."""
    M, ego, ents, X, V, EX, EV, EA = (sim[k] for k in ("M", "ego", "ents", "X", "V", "EX", "EV", "EA"))
    base, lc, red = sim["base"], sim["lc"], sim["red"]
    pose0 = EX[i]
    # route centerline: the route lanes from the lane that holds the rear axle at step i
    q = int(np.argmin(np.hypot(*(base[:, :2] - pose0[:2]).T)))
    dl = lc[-1] if lc is not None and abs(to_local(pose0[None], base[q])[0, 1]) > abs(lc[-1]) / 2 else 0.0
    cl_w = resample(offset(base, dl))
    q = int(np.argmin(np.hypot(*(cl_w[:, :2] - pose0[:2]).T)))
    centerline = to_local(cl_w[max(0, q - 30): q + 200], pose0)
    # objects within 100 m: 11 keyframes 0..5 s at 2 Hz, centre boxes and velocities in the local frame
    keep = [m for m in range(len(ents)) if np.hypot(*(X[m, i, :2] - pose0[:2])) < 100]
    kf = i + K * np.arange(11)
    boxes = np.zeros((len(keep), 11, 7))
    for r, m in enumerate(keep):
        loc = to_local(X[m, kf], pose0)
        boxes[r] = np.c_[loc, np.full(11, ents[m].l), np.full(11, ents[m].w), V[m, kf, None] * np.stack([np.cos(loc[:, 2]), np.sin(loc[:, 2])], 1)]
    lanes = {j: to_local(lane_polygon(L), pose0) for j, L in M.lanes.items()}
    groups = {M.lanes[j]["group"] for j in ego["ids"]} | ({M.lanes[ego["ids"][0]]["group"]})
    yaw_rate = np.angle(np.exp(1j * (EX[i + 1, 2] - EX[i - 1, 2]))) / (2 * DT)
    light_ids, light_polygons, light_red = light_states(M, lanes)
    cache = MetricCache(
        ego=np.array([0, 0, 0, EV[i], 0, EA[i], EV[i] * yaw_rate]),
        obj_tokens=[f"{sim['token']}_{m}" for m in keep], obj_types=[ents[m].kind for m in keep], obj_boxes=boxes,
        obj_present=np.ones((len(keep), 11), bool),
        drivable_polygons=[to_local(p, pose0) for p, _ in M.drivable], drivable_types=[t for _, t in M.drivable],
        lane_polygons=list(lanes.values()), lane_ids=list(lanes), route_lane_ids=[j for j in M.lanes if M.lanes[j]["group"] in groups],
        centerline=centerline, speed_limit=float(sim["limit"]),
        red_light_polygons=[lanes[j] for j in M.lanes if red and M.lanes[j]["group"] == M.lanes[ego["ids"][1]]["group"]],
        light_lane_ids=light_ids, light_polygons=light_polygons, light_red=light_red,
        past_ego_states=np.stack([ego_state(sim, j, pose0) for j in (i - 3 * K, i - 2 * K, i - K)]))  # -1.5..-0.5 s
    camera, bev = sensors(cfg, sim, i)
    expert = to_local(EX[i + K: i + 8 * K + 1: K], pose0)
    return dict(token=token, ego_history=to_local(EX[i - 3 * K: i + 1: K], pose0), velocity=np.array([EV[i], 0.0]),
                acceleration=cache.ego[5:7].copy(), command=driving_command(centerline), expert=expert, camera=camera,
                bev=bev, metric_cache=cache)
