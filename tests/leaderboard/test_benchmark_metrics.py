"""Benchmark metrics equal plain python-loop references, reproduce the published threshold
tables and hand cases, and merge across batches exactly like one big batch."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from hdgt_jax.data.datasets import registry
from hdgt_jax.leaderboard import argoverse2, interaction, waymo
from hdgt_jax.leaderboard._common import check_rows

# ----------------------------------------------------------------------------- inputs


def random_rows(seed: int, n: int = 14, k: int = 6, f: int = 30, scenes: int = 4) -> dict:
    """Random rows: agents in a small area (so some collide), noisy modes (so some miss)."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-6, 6, (n, 2))
    vel = rng.normal(0, 3, (n, 2))
    gt = start[:, None] + np.cumsum(vel[:, None] * 0.1 + rng.normal(0, 0.05, (n, f, 2)), 1)
    traj = gt[:, None] + np.cumsum(rng.normal(0, 0.3, (n, k, f, 2)), 2)
    if k > 1:
        traj[:, 1, :3] = start[:, None]  # a mode that starts without moving: heading is held
    prob = rng.dirichlet(np.ones(k), n)
    prob = -np.sort(-prob, axis=-1)
    gt_mask = np.ones((n, f), bool)
    gt_mask[rng.random(n) < 0.15, rng.integers(0, f)] = False
    gt_mask[0, -1] = False  # final label missing
    gt_mask[min(1, n - 1), :-1] = False  # only the final label
    scene = np.sort(rng.integers(0, scenes, n))
    is_ego, is_focal = np.zeros(n, bool), np.zeros(n, bool)
    for s in np.unique(scene):
        if rng.random() < 0.8:
            is_ego[np.flatnonzero(scene == s)[0]] = True
        is_focal[np.flatnonzero(scene == s)[-1]] = True  # AV2: one focal track per scene
    return {
        "scene": scene,
        "agent_type": rng.integers(0, 4, n),
        "traj": traj,
        "prob": prob,
        "gt": gt,
        "gt_mask": gt_mask,
        "gt_heading": rng.uniform(-np.pi, np.pi, (n, f)),
        "gt_vel": rng.normal(0, 6, (n, f, 2)),
        "cur_xy": start,
        "cur_heading": rng.uniform(-np.pi, np.pi, n),
        "cur_vel": rng.normal(0, 6, (n, 2)),
        "length": rng.choice([3.0, 4.5, 9.0], n) + rng.uniform(0, 0.9, n),
        "width": rng.uniform(1.5, 2.5, n),
        "is_ego": is_ego,
        "is_focal": is_focal,
    }


def take(rows: dict, idx: np.ndarray) -> dict:
    return {name: v[idx] for name, v in rows.items()}


def assert_tree_close(a, b, path="acc"):
    assert type(a) is type(b) or not isinstance(a, dict | np.ndarray), path
    if isinstance(a, dict):
        assert set(a) == set(b), (path, set(a) ^ set(b))
        for key in a:
            assert_tree_close(a[key], b[key], f"{path}[{key!r}]")
    elif isinstance(a, np.ndarray):
        np.testing.assert_allclose(a, b, err_msg=path)
    elif a is None or b is None:
        assert a is b, path
    else:
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12, nan_ok=True), path


def rot(h: float) -> np.ndarray:
    return np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]])


# ------------------------------------------------------------------- INTERACTION reference


def ref_centres(x, y, yaw, length, width):
    """The circle list of calculate_collision.py, one step."""
    c, s = math.cos(yaw), math.sin(yaw)
    h = (length - width) / 2
    out = [(x - h * c, y - h * s), (x + h * c, y + h * s)]
    if length >= 4.0:
        out.append((x, y))
    if length >= 8.0:
        out += [(x - h * c / 2, y - h * s / 2), (x + h * c / 2, y + h * s / 2)]
    return out


def ref_collide(ca, cb, wa, wb):
    thr = (wa + wb) / math.sqrt(3.8)
    return any(math.dist(p, q) < thr for p in ca for q in cb)


def ref_headings(path, cur_xy, cur_heading, min_step):
    out, h, prev = [], cur_heading, cur_xy
    for p in path:
        if math.dist(p, prev) > min_step:
            h = math.atan2(p[1] - prev[1], p[0] - prev[0])
        out.append(h)
        prev = p
    return out


def ref_miss(pred, gt, yaw, speed):
    d = pred - gt
    lon = math.cos(yaw) * d[0] + math.sin(yaw) * d[1]
    lat = -math.sin(yaw) * d[0] + math.cos(yaw) * d[1]
    if speed < 1.4:
        thr = 1.0
    elif speed <= 11.0:
        thr = 1.0 + (speed - 1.4) / (11.0 - 1.4)
    else:
        thr = 2.0
    return abs(lat) > 1.0 or abs(lon) > thr


def interaction_reference(rows: dict, min_step: float = 0.05, yaws=None) -> dict:
    """The challenge's metrics by plain loops; ``yaws`` [N, K, F]: the predicted yaws as a
    submission file gives them (default: ``ref_headings`` of the trajectories)."""
    n, k, f, _ = rows["traj"].shape
    per = {m: [] for m in ("minADE", "minFDE", "MR")}
    ade, fde, miss = {}, {}, {}
    for i in range(n):
        if not rows["gt_mask"][i].all():
            continue
        gt = rows["gt"][i]
        err = [[math.dist(rows["traj"][i, m, t], gt[t]) for t in range(f)] for m in range(k)]
        ade[i] = [sum(e) / f for e in err]
        fde[i] = [e[-1] for e in err]
        speed = float(np.hypot(*rows["gt_vel"][i, -1]))
        yaw = rows["gt_heading"][i, -1]
        miss[i] = [ref_miss(rows["traj"][i, m, -1], gt[-1], yaw, speed) for m in range(k)]
        per["minADE"].append(min(ade[i]))
        per["minFDE"].append(min(fde[i]))
        per["MR"].append(float(all(miss[i])))
    joint = {m: [] for m in interaction.SCENE_METRICS}

    def centres(i, m):  # per step, of agent i's mode m
        path = rows["traj"][i, m]
        if yaws is None:
            hs = ref_headings(path, rows["cur_xy"][i], rows["cur_heading"][i], min_step)
        else:
            hs = yaws[i, m]
        return [ref_centres(*path[t], hs[t], rows["length"][i], rows["width"][i]) for t in range(f)]

    for s in np.unique(rows["scene"]):
        members = [i for i in ade if rows["scene"][i] == s and not rows["is_ego"][i]]
        if not members:
            continue
        joint["minJointADE"].append(min(np.mean([ade[i][m] for i in members]) for m in range(k)))
        joint["minJointFDE"].append(min(np.mean([fde[i][m] for i in members]) for m in range(k)))
        rates = [np.mean([miss[i][m] for i in members]) for m in range(k)]
        joint["minJointMR"].append(min(rates))
        cs = {(i, m): centres(i, m) for i in members for m in range(k)}
        w = rows["width"]
        collided = [
            any(
                ref_collide(cs[a, m][t], cs[b, m][t], w[a], w[b])
                for a in members
                for b in members
                if a < b
                for t in range(f)
            )
            for m in range(k)
        ]
        joint["CrossCollisionRate"].append(sum(collided) / 6)  # "collision_num / 6"
        free = [r for r, c in zip(rates, collided, strict=True) if not c]
        joint["ConsistentMinJointMR"].append(min(free) if free else 1.0)
        egos = [i for i in ade if rows["scene"][i] == s and rows["is_ego"][i]]
        if egos:
            e = egos[0]
            ego_c = [
                ref_centres(*rows["gt"][e, t], rows["gt_heading"][e, t], rows["length"][e], w[e])
                for t in range(f)
            ]
            hit = [
                any(
                    ref_collide(ego_c[t], cs[a, m][t], w[e], w[a])
                    for a in members
                    for t in range(f)
                )
                for m in range(k)
            ]
            joint["EgoCollisionRate"].append(float(all(hit)))
    out = {m: float(np.mean(v)) if v else None for m, v in {**per, **joint}.items()}
    out["num_targets"] = len(ade)
    out["num_skipped"] = n - len(ade)
    out["num_scenes"] = len(joint["minJointADE"])
    out["num_ego_scenes"] = len(joint["EgoCollisionRate"])
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_interaction_matches_reference(seed):
    rows = random_rows(seed)
    got = interaction.finalize(interaction.accumulate(rows))
    want = interaction_reference(rows)
    assert got == pytest.approx(want, nan_ok=True)
    assert got["num_skipped"] >= 2  # rows 0 and 1 lack labels


def test_interaction_reference_is_not_trivial():
    """The random scenes exercise both outcomes of every rate (else the match proves little)."""
    vals = [interaction_reference(random_rows(s)) for s in range(3)]
    for m in ("MR", "CrossCollisionRate", "minJointMR"):
        assert 0 < np.mean([v[m] for v in vals]) < 1, m


SPEED_TABLE = [(0.5, 1.0), (1.4, 1.0), (6.2, 1.5), (11.0, 2.0), (20.0, 2.0)]


@pytest.mark.parametrize(("speed", "thr_lon"), SPEED_TABLE)
def test_interaction_mr_threshold_table(speed, thr_lon):
    yaw = 0.7  # lateral / longitudinal are not x / y
    gt = np.array([3.0, -2.0])
    # (longitudinal, lateral) errors in the GT frame and whether the mode misses.
    cases = [
        ((0.0, 0.9), False),
        ((0.0, 1.1), True),
        ((0.0, -1.1), True),
        ((thr_lon - 0.01, 0.0), False),
        ((thr_lon + 0.01, 0.0), True),
        ((-(thr_lon + 0.01), 0.5), True),
        ((-(thr_lon - 0.01), -0.9), False),
    ]
    pred = np.array([gt + rot(yaw) @ np.array(e) for e, _ in cases])  # [K, 2]
    got = interaction.mode_misses(pred[None], gt[None], np.array([yaw]), np.array([speed]))
    np.testing.assert_array_equal(got[0], [m for _, m in cases])
    # Through accumulate, with one mode per target: MR is the fraction of missing modes.
    f = 4
    rows = random_rows(0, n=len(cases), k=1, f=f, scenes=1)
    rows["gt"][:] = gt
    rows["gt_mask"][:] = True
    rows["traj"][:, 0] = pred[:, None]
    rows["gt_heading"][:, -1] = yaw
    rows["gt_vel"][:, -1] = speed * np.array([math.cos(1.0), math.sin(1.0)])  # speed, not vx
    res = interaction.finalize(interaction.accumulate(rows))
    assert res["MR"] == pytest.approx(np.mean([m for _, m in cases]))


def test_collision_circle_layouts():
    xy, heading, w = np.zeros((3, 2)), np.zeros(3), np.full(3, 2.0)
    c = interaction.circle_centres(xy, heading, np.array([3.0, 6.0, 10.0]), w)
    np.testing.assert_allclose(c[0, :2, 0], [-0.5, 0.5])  # l < 4: 2 circles at +-(l-w)/2
    assert np.isnan(c[0, 2:]).all()
    np.testing.assert_allclose(c[1, :3, 0], [0.0, -2.0, 2.0])  # 4 <= l < 8: and the centre
    assert np.isnan(c[1, 3:]).all()
    np.testing.assert_allclose(c[2, :, 0], [0.0, -4.0, 4.0, -2.0, 2.0])  # l >= 8: and quarters
    np.testing.assert_allclose(c[..., 1][np.isfinite(c[..., 1])], 0.0)
    turned = interaction.circle_centres(
        np.array([[1.0, 1.0]]), np.array([np.pi / 2]), w[:1] + 1, w[:1]
    )
    np.testing.assert_allclose(turned[0, :2], [[1.0, 0.5], [1.0, 1.5]], atol=1e-12)


def collide(xy1, l1, w1, xy2, l2, w2, h1=0.0, h2=0.0) -> bool:
    c1 = interaction.circle_centres(np.array([xy1]), np.array([h1]), np.array([l1]), np.array([w1]))
    c2 = interaction.circle_centres(np.array([xy2]), np.array([h2]), np.array([l2]), np.array([w2]))
    return bool(interaction.circles_collide(c1, c2, np.array([w1]), np.array([w2]))[0])


def test_collision_hand_cases():
    thr = 4.0 / math.sqrt(3.8)  # two 2 m wide cars: 2.052 m between centre rows
    assert collide((0, 0), 4.5, 2.0, (0, 2.0), 4.5, 2.0)  # side by side, touching
    assert collide((0, 0), 4.5, 2.0, (0, thr - 0.01), 4.5, 2.0)
    assert not collide((0, 0), 4.5, 2.0, (0, thr + 0.01), 4.5, 2.0)  # side by side, apart
    assert not collide((0, 0), 4.5, 2.0, (0, 3.0), 4.5, 2.0, h2=0.3)
    # A 1 m wide agent 1.5 m beside a car's centre: only the centre circle (4 <= l < 8) hits.
    assert collide((0, 0), 5.0, 2.0, (0, 1.5), 1.0, 1.0)
    assert not collide((0, 0), 3.9, 2.0, (0, 1.5), 1.0, 1.0)  # l < 4: no centre circle
    # Beside a long vehicle's quarter point: only the l >= 8 quarter circles hit.
    assert collide((0, 0), 10.0, 2.0, (2.0, 1.5), 1.0, 1.0)
    assert not collide((0, 0), 7.9, 2.0, (2.0, 1.5), 1.0, 1.0)


def test_motion_heading_is_held_when_not_moving():
    path = np.array([[0.0, 0.0], [0.01, 0.0], [0.0, 1.0], [0.0, 1.001], [-1.0, 1.0]])
    h = interaction.motion_heading(path[None, None], np.zeros((1, 2)), np.array([0.3]), 0.05)
    turn = math.atan2(1.0, -0.01)
    np.testing.assert_allclose(h[0, 0], [0.3, 0.3, turn, turn, math.atan2(-0.001, -1.0)])


def test_interaction_cross_collision_hand_case():
    """Two cars, 3 joint modes: side by side 2 m apart in mode 0, 5 m apart in modes 1, 2.
    The challenge divides the collisions by 6, not by the model's 3 modes."""
    f = 5
    rows = random_rows(0, n=3, k=3, f=f, scenes=1)
    xs = np.arange(1, f + 1) * 1.0
    rows["cur_xy"] = np.array([[0.0, 0.0], [0.0, 2.0], [50.0, 50.0]])
    rows["cur_heading"][:] = 0.0
    rows["traj"][0, :] = np.stack([xs, np.zeros(f)], -1)
    rows["traj"][1, 0] = np.stack([xs, np.full(f, 2.0)], -1)
    rows["traj"][1, 1:] = np.stack([xs, np.full(f, 5.0)], -1)
    rows["traj"][2] = rows["traj"][0] + 50.0  # the interesting agent, far away
    rows["length"][:], rows["width"][:] = 4.5, 2.0
    rows["is_ego"] = np.array([False, False, True])
    rows["gt"] = rows["traj"][:, 1].copy()  # mode 1 is exact: no misses there
    rows["gt_mask"][:] = True
    rows["gt_heading"][:] = 0.0
    res = interaction.finalize(interaction.accumulate(rows))
    assert res["CrossCollisionRate"] == pytest.approx(1 / 6)  # 1 collision in 3 modes
    assert res["EgoCollisionRate"] == 0.0
    assert res["minJointFDE"] == 0.0
    assert res["ConsistentMinJointMR"] == 0.0  # the collision-free mode 1 is exact
    assert res["num_scenes"] == 1 and res["num_targets"] == 3
    assert res["num_ego_scenes"] == 1


def _parked_pair_rows() -> dict:
    """Two cars parked side by side 2.2 m apart, facing north, every mode standing still (the
    exact future); the interesting agent drives by far away. Facing north they are clear of
    each other (2.2 m > (2 + 2) / sqrt(3.8) between the circle rows); turned to 0 rad they
    would overlap."""
    k, f = 6, 30
    rows = random_rows(0, n=3, k=k, f=f, scenes=1)
    rows["cur_xy"] = np.array([[100.0, 50.0], [102.2, 50.0], [200.0, 50.0]])
    rows["cur_heading"] = np.array([np.pi / 2, np.pi / 2, 0.0])
    rows["traj"] = np.broadcast_to(rows["cur_xy"][:, None, None], (3, k, f, 2)).copy()
    rows["traj"][2] += np.stack([np.arange(1, f + 1) * 1.0, np.zeros(f)], -1)  # drives east
    rows["gt"] = rows["traj"][:, 0].copy()
    rows["gt_mask"][:] = True
    rows["gt_heading"] = np.repeat(rows["cur_heading"][:, None], f, 1)
    rows["gt_vel"][:] = 0.0
    rows["length"][:], rows["width"][:] = 4.5, 2.0
    rows["is_ego"] = np.array([False, False, True])
    return rows


def _read_multi_agent_csv(path, track_ids, k) -> tuple[np.ndarray, np.ndarray]:
    """(traj [N, K, 30, 2], yaw [N, K, 30]) of ``track_ids`` from a multi-agent file."""
    with open(path, newline="") as f:
        read = list(csv.DictReader(f))
    out = np.zeros((len(track_ids), k, 30, 3))
    for r in read:
        i, t = track_ids.index(int(r["track_id"])), int(r["frame_id"]) - 11
        for m in range(k):
            out[i, m, t] = [float(r[f"{c}{m + 1}"]) for c in ("x", "y", "psi_rad")]
    return out[..., :2], out[..., 2]


def test_interaction_submission_scores_what_the_local_metrics_score(tmp_path):
    """The written multi-agent file, scored as the challenge does (its own psi_rad), gives
    the local collision metrics: parked cars keep their heading in both."""
    from hdgt_jax import evaluation

    rows = _parked_pair_rows()
    ids, frames = [4, 9, 1], np.arange(1, 41)
    meta = {"scenario": "DR_T", "case_id": 3, "frame_ids": frames, "timestamps_ms": frames * 100}
    sub = {**rows, "scene": np.zeros(3, int), "agent_id": np.array(ids)}
    evaluation.write_submission("interaction", str(tmp_path), sub, [meta])
    traj, yaw = _read_multi_agent_csv(tmp_path / "multi_agent" / "DR_T_sub.csv", ids, 6)
    np.testing.assert_allclose(traj, rows["traj"], atol=1e-4)
    local = interaction.finalize(interaction.accumulate(rows))
    from_file = interaction_reference({**rows, "traj": traj}, yaws=yaw)
    for m in ("CrossCollisionRate", "ConsistentMinJointMR", "minJointMR"):
        assert local[m] == pytest.approx(from_file[m], abs=1e-9), m
    assert local["CrossCollisionRate"] == 0.0 and local["ConsistentMinJointMR"] == 0.0
    np.testing.assert_allclose(yaw[:2], np.pi / 2, atol=1e-4)  # not 0 rad: standing still


# ---------------------------------------------------------------------- Waymo reference


def ref_classify(cur_xy, cur_h, cur_v, gt, mask, gt_h, gt_v):
    valid = np.flatnonzero(mask)
    if len(valid) == 0:
        return None
    e = valid[-1]
    dx_g, dy_g = gt[e] - cur_xy
    dx = math.cos(cur_h) * dx_g + math.sin(cur_h) * dy_g
    dy = -math.sin(cur_h) * dx_g + math.cos(cur_h) * dy_g
    dh = math.remainder(gt_h[e] - cur_h, 2 * math.pi)
    speed = max(math.hypot(*cur_v), math.hypot(*gt_v[e]))
    if speed < 2.0 and math.hypot(dx_g, dy_g) < 3.0:
        return "STATIONARY"
    if abs(dh) < math.pi / 6:
        if abs(dy) < 2.5:
            return "STRAIGHT"
        return "STRAIGHT_RIGHT" if dy < 0 else "STRAIGHT_LEFT"
    if dy < 0:
        return "RIGHT_TURN"  # RIGHT_U_TURN is binned with RIGHT_TURN for mAP
    return "LEFT_U_TURN" if dx < 0 else "LEFT_TURN"


def ref_ap(samples, num_gt):
    """Waymo's backwards scan over the P/R curve."""
    samples = sorted(samples, key=lambda s: (-s[0], s[1]))
    tp, curve = 0, []
    for i, (_, is_tp) in enumerate(samples):
        tp += is_tp
        curve.append((tp / (i + 1), tp / num_gt))
    high, area = curve[-1], 0.0
    for p, r in reversed(curve):
        if p > high[0]:
            area += high[0] * (high[1] - r)
            high = (p, r)
    return area + high[0] * high[1]


def waymo_reference(rows: dict) -> dict:
    n, k_all, f, _ = rows["traj"].shape
    k = min(k_all, 6)
    out = {}
    for g, code in waymo.TYPE_GROUPS.items():
        res = {}
        for m, lat_t, lon_t in zip((5, 9, 15), (1.0, 1.8, 3.0), (2.0, 3.6, 6.0), strict=True):
            h = f"{(m + 1) // 2}s"
            ades, fdes, misses, buckets, soft = [], [], [], {}, {}
            for i in range(n):
                if rows["agent_type"][i] != code:
                    continue
                order = sorted(range(k), key=lambda j: -rows["prob"][i, j])
                idx = [(s + 1) * 5 - 1 for s in range(m + 1)]
                valid = [t for t in idx if rows["gt_mask"][i, t]]
                errs = [
                    [math.dist(rows["traj"][i, j, t], rows["gt"][i, t]) for t in valid]
                    for j in order
                ]
                if valid:
                    ades.append(min(sum(e) / len(e) for e in errs))
                t = idx[-1]
                if not rows["gt_mask"][i, t]:
                    continue
                fdes.append(min(math.dist(rows["traj"][i, j, t], rows["gt"][i, t]) for j in order))
                speed = math.hypot(*rows["cur_vel"][i])
                scale = (
                    0.5 if speed < 1.4 else 1.0 if speed > 11 else 0.5 + 0.5 * (speed - 1.4) / 9.6
                )
                yaw = rows["gt_heading"][i, t]
                within = []
                for j in order:
                    d = rows["traj"][i, j, t] - rows["gt"][i, t]
                    lon = math.cos(yaw) * d[0] + math.sin(yaw) * d[1]
                    lat = -math.sin(yaw) * d[0] + math.cos(yaw) * d[1]
                    within.append(abs(lat) / scale <= lat_t and abs(lon) / scale <= lon_t)
                misses.append(float(not any(within)))
                b = ref_classify(
                    *(
                        rows[x][i]
                        for x in (
                            "cur_xy",
                            "cur_heading",
                            "cur_vel",
                            "gt",
                            "gt_mask",
                            "gt_heading",
                            "gt_vel",
                        )
                    )
                )
                samples, num_gt = buckets.get(b, ([], 0))
                kept, _ = soft.get(b, ([], 0))
                found = False
                for j, w in zip(order, within, strict=True):
                    samples.append((rows["prob"][i, j], w and not found))
                    if not (w and found):  # soft mAP: a later match is left out
                        kept.append((rows["prob"][i, j], w))
                    found = found or w
                buckets[b] = (samples, num_gt + 1)
                soft[b] = (kept, num_gt + 1)
            res[f"minADE_{h}"] = np.mean(ades) if ades else None
            res[f"minFDE_{h}"] = np.mean(fdes) if fdes else None
            res[f"MR_{h}"] = np.mean(misses) if misses else None
            res[f"overlap_rate_{h}"] = None  # no objects given
            aps = [ref_ap(s, c) for s, c in buckets.values()]
            res[f"mAP_{h}"] = np.mean(aps) if aps else None
            aps = [ref_ap(s, c) for s, c in soft.values()]
            res[f"soft_mAP_{h}"] = np.mean(aps) if aps else None
        for metric in waymo.METRICS:
            vals = [res[f"{metric}_{h}"] for h in ("3s", "5s", "8s")]
            vals = [v for v in vals if v is not None]
            res[metric] = np.mean(vals) if vals else None
        res["num_targets"] = int(np.sum(rows["agent_type"] == code))
        out[g] = res
    for key in out["vehicle"]:
        if key != "num_targets":
            vals = [out[g][key] for g in waymo.TYPE_GROUPS if out[g][key] is not None]
            out[key] = np.mean(vals) if vals else None
    out["num_targets"] = sum(out[g]["num_targets"] for g in waymo.TYPE_GROUPS)
    return out


def waymo_rows(seed: int, n: int = 24) -> dict:
    rows = random_rows(seed, n=n, k=7, f=80)  # 7 modes: only the top 6 count
    rng = np.random.default_rng(seed + 100)
    rows["prob"] = rng.dirichlet(np.ones(7), n)  # not sorted: the metric sorts by score
    rows["gt_mask"] = rng.random((n, 80)) < 0.9
    rows["gt_mask"][2] = False  # no valid future at all
    rows["cur_vel"] *= rng.choice([0.1, 1.0], (n, 1))  # some slow agents: the scale ramp
    heading_walk = rows["cur_heading"][:, None] + np.cumsum(rng.normal(0, 0.03, (n, 80)), 1)
    rows["gt_heading"] = heading_walk  # some straight, some turning
    return rows


@pytest.mark.parametrize("seed", [0, 1])
def test_waymo_matches_reference(seed):
    rows = waymo_rows(seed)
    got = waymo.finalize(waymo.accumulate(rows))
    want = waymo_reference(rows)
    assert set(got) - {"count"} == set(want)
    for g in waymo.TYPE_GROUPS:
        assert got[g].pop("count")["minFDE_8s"] == sum(
            rows["gt_mask"][:, 79] & (rows["agent_type"] == waymo.TYPE_GROUPS[g])
        )
    assert_tree_close({k: got[k] for k in want}, want)


def test_waymo_reference_is_not_trivial():
    rows = waymo_rows(0, n=60)
    want = waymo_reference(rows)
    assert 0 < want["MR"] < 1 and 0 < want["mAP"] < 1
    fields = ("cur_xy", "cur_heading", "cur_vel", "gt", "gt_mask", "gt_heading", "gt_vel")
    shapes = waymo.classify_track(*(rows[x] for x in fields))
    assert len(np.unique(shapes)) >= 4


@pytest.mark.parametrize(
    ("speed", "scale"), [(0.5, 0.5), (1.4, 0.5), (6.2, 0.75), (11.0, 1.0), (20.0, 1.0)]
)
def test_waymo_speed_scaled_thresholds(speed, scale):
    assert waymo.speed_scale(np.array(speed)) == pytest.approx(scale)
    # 3 s horizon (prediction step 5 = future index 29): thresholds (1.0, 2.0) * scale.
    yaw = -2.0
    cases = [((0.0, 0.98), False), ((0.0, 1.02), True), ((1.98, 0.0), False), ((-2.02, 0), True)]
    rows = random_rows(0, n=len(cases), k=1, f=30)
    rows["agent_type"][:] = 0
    rows["gt_mask"][:] = True
    rows["gt_heading"][:, 29] = yaw
    rows["cur_vel"] = np.tile([0.0, speed], (len(cases), 1))
    for i, ((lon, lat), _) in enumerate(cases):
        rows["traj"][i, 0, 29] = rows["gt"][i, 29] + rot(yaw) @ (np.array([lon, lat]) * scale)
    acc = waymo.accumulate(
        rows, measurement_steps=(5,), lateral_thresholds_m=(1.0,), longitudinal_thresholds_m=(2.0,)
    )
    res = waymo.finalize(acc)
    assert res["vehicle"]["MR_3s"] == pytest.approx(np.mean([m for _, m in cases]))


def test_waymo_map_hand_case():
    """Three straight targets, two modes each, scores and hits chosen by hand.

    Samples by score: 0.9 TP, 0.7 FP, 0.6 FP, 0.4 TP, 0.3 FP, 0.1 FP (0.1 is within the
    thresholds but its target already has a TP). Precision 1, 1/2, 1/3, 1/2, 2/5, 1/3 at
    recall 1/3, 1/3, 1/3, 2/3, 2/3, 2/3 -> AP = 1/3 * 1 + 1/3 * 1/2 = 1/2.
    """
    f = 30
    rows = random_rows(0, n=3, k=2, f=f)
    rows["agent_type"][:] = 0
    rows["cur_xy"][:] = 0.0
    rows["cur_heading"][:] = 0.0
    rows["cur_vel"] = np.tile([10.0, 0.0], (3, 1))
    rows["gt"] = np.tile(np.stack([np.arange(1, f + 1), np.zeros(f)], -1), (3, 1, 1))
    rows["gt_mask"][:] = True
    rows["gt_heading"][:] = 0.0
    rows["gt_vel"] = np.tile([10.0, 0.0], (3, f, 1))
    rows["prob"] = np.array([[0.9, 0.1], [0.6, 0.4], [0.7, 0.3]])
    off = np.array([[0.0, 0.1], [5.0, 0.0], [5.0, 5.0]])  # lateral error of each mode
    rows["traj"] = rows["gt"][:, None] + np.stack([np.zeros_like(off), off], -1)[:, :, None]
    acc = waymo.accumulate(
        rows, measurement_steps=(5,), lateral_thresholds_m=(1.0,), longitudinal_thresholds_m=(2.0,)
    )
    straight = acc["vehicle"]["3s"]["mAP"]["STRAIGHT"]
    assert straight["num_gt"] == 3
    np.testing.assert_array_equal(straight["tp"], [True, False, False, True, False, False])
    res = waymo.finalize(acc)
    assert res["vehicle"]["mAP_3s"] == pytest.approx(0.5)
    assert res["vehicle"]["MR_3s"] == pytest.approx(1 / 3)
    assert res["vehicle"]["soft_mAP_3s"] == pytest.approx(0.5)  # the skipped 0.1 ranks last
    assert res["pedestrian"]["mAP_3s"] is None


def test_average_precision_ties_put_false_positives_first():
    assert waymo.average_precision(np.array([0.5, 0.5]), np.array([True, False]), 1) == 0.5
    assert waymo.average_precision(np.array([0.6, 0.5]), np.array([True, False]), 1) == 1.0
    assert waymo.average_precision(np.zeros(0), np.zeros(0, bool), 0) == 0.0


def test_classify_track_hand_cases():
    # (end position, end heading, speed) from the origin heading +x.
    cases = {
        "STATIONARY": ((1.0, 0.5), 0.0, 1.0),
        "STRAIGHT": ((30.0, 1.0), 0.1, 10.0),
        "STRAIGHT_LEFT": ((30.0, 4.0), 0.1, 10.0),
        "STRAIGHT_RIGHT": ((30.0, -4.0), -0.1, 10.0),
        "LEFT_TURN": ((15.0, 15.0), 1.5, 8.0),
        "RIGHT_TURN": ((15.0, -15.0), -1.5, 8.0),
        "LEFT_U_TURN": ((-2.0, 8.0), 3.1, 5.0),
        "RIGHT_U_TURN": ((-2.0, -8.0), -3.1, 5.0),
    }
    n, f = len(cases), 10
    gt = np.zeros((n, f, 2))
    gt_heading = np.zeros((n, f))
    gt_vel = np.zeros((n, f, 2))
    mask = np.ones((n, f), bool)
    mask[:, -1] = False  # classification reads the last *valid* step
    for i, (end, h, v) in enumerate(cases.values()):
        gt[i, -2], gt[i, -1] = end, (99.0, 99.0)
        gt_heading[i, -2], gt_vel[i, -2] = h, (v, 0.0)
    cur_vel = np.array([[v, 0.0] for _, _, v in cases.values()])
    got = waymo.classify_track(np.zeros((n, 2)), np.zeros(n), cur_vel, gt, mask, gt_heading, gt_vel)
    assert [waymo.TrajectoryType(t).name for t in got] == list(cases)
    mask[0] = False
    assert (
        waymo.classify_track(np.zeros((n, 2)), np.zeros(n), cur_vel, gt, mask, gt_heading, gt_vel)[
            0
        ]
        == -1
    )


def test_waymo_bins_right_u_turns_with_right_turns():
    f = 30
    rows = random_rows(0, n=1, k=2, f=f)
    rows["agent_type"][:] = 0
    rows["gt_mask"][:] = True
    rows["cur_xy"][:], rows["cur_heading"][:] = 0.0, 0.0
    rows["gt"][0, -1] = (-2.0, -8.0)  # behind and to the right, heading reversed
    rows["gt_heading"][0, -1] = -3.1
    acc = waymo.accumulate(
        rows, measurement_steps=(5,), lateral_thresholds_m=(1.0,), longitudinal_thresholds_m=(2.0,)
    )
    assert acc["vehicle"]["3s"]["mAP"]["RIGHT_TURN"]["num_gt"] == 1
    assert "RIGHT_U_TURN" not in acc["vehicle"]["3s"]["mAP"]


def test_waymo_rejects_short_futures():
    with pytest.raises(ValueError, match="measurement step 15"):
        waymo.accumulate(random_rows(0, f=30))


# ------------------------------------------------------------------- Argoverse 2 reference


def av2_reference(rows: dict, prefix: str = "", focal_only: bool = True) -> dict:
    out = {}
    chosen = [i for i in range(len(rows["traj"])) if rows["is_focal"][i] or not focal_only]
    valid = [i for i in chosen if rows["gt_mask"][i, -1]]
    for k in (6, 1):
        vals = {m: [] for m in argoverse2.METRICS}
        for i in valid:
            order = sorted(range(rows["prob"].shape[1]), key=lambda j: -rows["prob"][i, j])[:k]
            steps = np.flatnonzero(rows["gt_mask"][i])
            ades, fdes = [], []
            for j in order:
                err = [math.dist(rows["traj"][i, j, t], rows["gt"][i, t]) for t in steps]
                ades.append(sum(err) / len(err))
                fdes.append(math.dist(rows["traj"][i, j, -1], rows["gt"][i, -1]))
            best = int(np.argmin(fdes))
            p = rows["prob"][i, order[best]] / sum(rows["prob"][i, j] for j in order)
            vals["minADE"].append(ades[best])
            vals["minFDE"].append(fdes[best])
            vals["MR"].append(float(fdes[best] > 2.0))
            vals["brier_minFDE"].append(fdes[best] + (1 - p) ** 2)
        out.update({f"{prefix}{m}_{k}": float(np.mean(v)) if v else None for m, v in vals.items()})
    out[prefix + "num_targets"] = len(valid)
    out[prefix + "num_skipped"] = len(chosen) - len(valid)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_argoverse2_matches_reference(seed):
    rows = random_rows(seed, n=40, f=60, scenes=12)
    rows["traj"] = rows["traj"] + np.random.default_rng(seed).normal(0, 1.0, rows["traj"].shape)
    got = argoverse2.finalize(argoverse2.accumulate(rows))
    want = av2_reference(rows)  # the leaderboard's: focal tracks only
    want.update(av2_reference(rows, prefix="scored_tracks/", focal_only=False))
    assert got == pytest.approx(want)
    assert 0 < want["MR_6"] <= want["MR_1"] < 1
    assert got["num_targets"] + got["num_skipped"] == len(np.unique(rows["scene"]))
    assert got["scored_tracks/num_targets"] + got["scored_tracks/num_skipped"] == 40


def test_argoverse2_scores_the_focal_track_only():
    """A scenario with a focal and a scored track: 1 target, not 2; the scored track's
    (perfect) forecast does not move the leaderboard's numbers."""
    f = 60
    rows = random_rows(0, n=2, k=6, f=f, scenes=1)
    rows["gt_mask"][:] = True
    rows["is_focal"] = np.array([False, True])
    rows["traj"][0] = rows["gt"][0]  # the scored track: exact
    rows["traj"][1] = rows["gt"][1] + np.array([3.0, 0.0])  # the focal track: 3 m off
    res = argoverse2.finalize(argoverse2.accumulate(rows))
    assert res["num_targets"] == 1 and res["scored_tracks/num_targets"] == 2
    assert res["minFDE_6"] == pytest.approx(3.0) and res["MR_6"] == 1.0
    assert res["scored_tracks/minFDE_6"] == pytest.approx(1.5)
    with pytest.raises(KeyError, match="is_focal"):
        argoverse2.accumulate({k: v for k, v in rows.items() if k != "is_focal"})
    none = argoverse2.finalize(argoverse2.accumulate({**rows, "is_focal": np.zeros(2, bool)}))
    assert none["num_targets"] == 0 and none["minADE_6"] is None


def test_argoverse2_minade_follows_the_min_fde_mode():
    f = 10
    rows = random_rows(0, n=1, k=2, f=f)
    rows["gt"] = np.zeros((1, f, 2))
    rows["gt_mask"][:] = True
    rows["prob"] = np.array([[0.7, 0.3]])
    rows["traj"] = np.zeros((1, 2, f, 2))
    rows["traj"][0, 0, :, 1] = 0.5
    rows["traj"][0, 0, -1, 1] = 1.0  # mode 0: ADE 0.55 (the smallest), FDE 1.0
    rows["traj"][0, 1, :, 1] = 2.0
    rows["traj"][0, 1, -1, 1] = 0.0  # mode 1: ADE 1.8, FDE 0.0 (the smallest)
    res = argoverse2.finalize(argoverse2.accumulate(rows, num_modes=(2, 1)))
    assert res["minFDE_2"] == pytest.approx(0.0)
    assert res["minADE_2"] == pytest.approx(1.8)  # the FDE-best mode's ADE, not min ADE 0.55
    assert res["brier_minFDE_2"] == pytest.approx(0.7**2)
    assert res["minADE_1"] == pytest.approx(0.55)  # K = 1: the most likely mode
    assert res["minFDE_1"] == pytest.approx(1.0)
    assert res["brier_minFDE_1"] == pytest.approx(1.0)
    assert waymo.SELECTION["minADE"] != argoverse2.SELECTION["minADE"]


def test_argoverse2_rejects_too_few_modes():
    with pytest.raises(ValueError, match="K = 6"):
        argoverse2.accumulate(random_rows(0, k=3, f=60))


# ------------------------------------------------------------------------ every module

# Every dataset's benchmark module, as the registry gives it.
METRIC_SETS = {name: registry.leaderboard_module(name) for name in registry.DATASET_MODULES}


@pytest.mark.parametrize("name", sorted(METRIC_SETS))
def test_merge_of_batches_equals_one_batch(name):
    module = METRIC_SETS[name]
    rows = waymo_rows(3, n=30) if name == "waymo" else random_rows(3, n=30, f=60)
    cut = np.searchsorted(rows["scene"], 2)  # batches hold whole scenes
    first, second = take(rows, np.arange(cut)), take(rows, np.arange(cut, len(rows["scene"])))
    merged = module.merge(module.accumulate(first), module.accumulate(second))
    whole = module.accumulate(rows)
    assert_tree_close(merged, whole)
    assert_tree_close(module.merge(module.zeros(), whole), whole)
    assert_tree_close(module.finalize(merged), module.finalize(whole))
    assert 0 < cut < len(rows["scene"])


@pytest.mark.parametrize("name", sorted(METRIC_SETS))
def test_empty_accumulator_is_none(name):
    module = METRIC_SETS[name]
    res = module.finalize(module.zeros())
    assert res["num_targets"] == 0
    for key in module.HEADLINE:
        assert res[key] is None, key
    suffix = "_6" if name == "argoverse2" else ""
    for metric in module.SELECTION:
        assert metric + suffix in res, metric


@pytest.mark.parametrize("name", ["argoverse2", "interaction"])
def test_values_over_nothing_print_as_na_and_save_as_null(name):
    from hdgt_jax import evaluation

    module = METRIC_SETS[name]
    res = evaluation._floats(module.finalize(module.zeros()))
    lines = evaluation.format_benchmark(name, res, module.HEADLINE).splitlines()
    assert lines[1].split() == [module.HEADLINE[0], "n/a"]
    assert "  num_targets" in "\n".join(lines)
    saved = json.loads(json.dumps(evaluation.json_safe(res), allow_nan=False))
    assert saved[module.HEADLINE[0]] is None and saved["num_targets"] == 0


def test_shape_errors_are_clear():
    rows = random_rows(0)
    with pytest.raises(KeyError, match="gt_heading"):
        interaction.accumulate({k: v for k, v in rows.items() if k != "gt_heading"})
    bad = dict(rows, gt=rows["gt"][:, :-1])
    with pytest.raises(ValueError, match="rows\\['gt'\\]"):
        interaction.accumulate(bad)
    assert check_rows(rows, ["traj", "gt"]) == {"N": 14, "K": 6, "F": 30}
