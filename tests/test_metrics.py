"""Tests of csnap_lib.metrics: 3D IoU (NOCS quirk and exact), pose errors, AP, mAP and Chamfer."""

import math

import numpy as np
import pytest

from csnap_lib import geometry as G
from csnap_lib import metrics as M

SIZE = np.array([0.1, 0.2, 0.1])
BOTTLE, BOWL, CAMERA, CAN, LAPTOP, MUG = 1, 2, 3, 4, 5, 6


def srt(R=None, t=(0.0, 0.0, 1.0), s=1.0):
    return G.sim3(np.eye(3) if R is None else R, t, s)


# --------------------------------------------------------------------------------------------- 3D IoU
@pytest.mark.parametrize("mode", ["nocs", "exact"])
def test_iou_of_identical_boxes_is_one(mode):
    T = srt(G.rot_x(0.3) @ G.rot_z(-0.7), (0.1, -0.05, 0.8), 0.5)
    assert M.compute_3d_iou(T, T, SIZE, SIZE, CAMERA, CAMERA, 1, mode=mode) == pytest.approx(1.0, abs=1e-9)


def test_iou_of_shifted_boxes_matches_the_published_table():
    # official-code notes, section 6.2: boxes (0.1, 0.2, 0.1), one shifted 2 cm in x
    at_1m = M.compute_3d_iou(srt(t=(0.02, 0, 1)), srt(t=(0, 0, 1)), SIZE, SIZE, CAMERA, CAMERA, 1)
    at_origin = M.compute_3d_iou(srt(t=(0.02, 0, 0)), srt(t=(0, 0, 0)), SIZE, SIZE, CAMERA, CAMERA, 1)
    assert at_1m == pytest.approx(0.922, abs=5e-4)
    assert at_origin == pytest.approx(0.512, abs=5e-4)
    for t0 in ((0, 0, 1), (0, 0, 0), (0.3, -0.2, 2.0)):  # the true IoU does not depend on where the boxes are
        shifted = np.add(t0, (0.02, 0, 0))
        exact = M.compute_3d_iou(srt(t=shifted), srt(t=t0), SIZE, SIZE, CAMERA, CAMERA, 1, mode="exact")
        assert exact == pytest.approx(0.08 / 0.12, abs=1e-9)  # overlap 8 cm of 10 -> 0.8 / (2 - 0.8)


def test_exact_iou_of_axis_aligned_boxes_is_analytic():
    a, b = np.array([0.1, 0.2, 0.3]), np.array([0.2, 0.1, 0.25])
    ta, tb = np.array([0.0, 0.0, 1.0]), np.array([0.03, -0.02, 1.05])
    overlap = np.prod(np.minimum(ta + a / 2, tb + b / 2) - np.maximum(ta - a / 2, tb - b / 2))
    expected = overlap / (a.prod() + b.prod() - overlap)
    got = M.compute_3d_iou(srt(t=tb), srt(t=ta), b, a, CAMERA, CAMERA, 1, mode="exact")
    assert got == pytest.approx(expected, rel=1e-9)
    # a box inside another: volume ratio; disjoint boxes: 0
    inner = M.compute_3d_iou(srt(t=ta), srt(t=ta, s=2.0), a, a, CAMERA, CAMERA, 1, mode="exact")
    assert inner == pytest.approx(1 / 8, rel=1e-9)
    assert M.compute_3d_iou(srt(t=(1, 0, 1)), srt(t=ta), a, a, CAMERA, CAMERA, 1, mode="exact") == 0.0


def test_exact_iou_of_rotated_boxes_against_monte_carlo():
    rng = np.random.default_rng(0)
    T1 = srt(G.rot_y(0.5) @ G.rot_x(0.3), (0.01, 0.0, 1.0))
    T2 = srt(G.rot_z(0.8), (-0.01, 0.02, 1.01))
    s1, s2 = np.array([0.12, 0.2, 0.08]), np.array([0.1, 0.15, 0.14])
    exact = M.compute_3d_iou(T1, T2, s1, s2, CAMERA, CAMERA, 1, mode="exact")
    assert exact == pytest.approx(M.compute_3d_iou(T2, T1, s2, s1, CAMERA, CAMERA, 1, mode="exact"), rel=1e-9)

    def inside(p, T, size):
        local = (p - T[:3, 3]) @ T[:3, :3]  # rotation only (s = 1)
        return np.all(np.abs(local) <= size / 2, axis=1)

    n = 400_000
    p = rng.uniform(-0.16, 0.16, size=(n, 3)) + [0.0, 0.0, 1.0]  # a cube holding both boxes
    in1, in2 = inside(p, T1, s1), inside(p, T2, s2)
    assert in1.sum() / n * 0.32**3 == pytest.approx(s1.prod(), rel=0.02)  # the sampling cube holds box 1
    mc = np.sum(in1 & in2) / np.sum(in1 | in2)
    assert 0.2 < exact < 0.9
    assert exact == pytest.approx(mc, abs=0.01)


def test_symmetric_iou_ignores_twist_about_y_for_a_bottle_not_a_laptop():
    gt = srt(G.rot_x(0.4), (0.05, 0.0, 0.9))
    twisted = gt @ G.make_pose(G.rot_y(2 * math.pi * 3 / 20), np.zeros(3))  # 54 degrees: one of the 20 tried
    for mode in ("nocs", "exact"):
        assert M.compute_3d_iou(twisted, gt, SIZE * [1, 1, 2], SIZE * [1, 1, 2], BOTTLE, BOTTLE, 1,
                                mode=mode) == pytest.approx(1.0, abs=1e-9)
        laptop = M.compute_3d_iou(twisted, gt, SIZE * [1, 1, 2], SIZE * [1, 1, 2], LAPTOP, LAPTOP, 1, mode=mode)
        assert laptop < 0.9
        # a mug is symmetric only when its handle is hidden; different classes never are
        hidden = M.compute_3d_iou(twisted, gt, SIZE * [1, 1, 2], SIZE * [1, 1, 2], MUG, MUG, 0, mode=mode)
        shown = M.compute_3d_iou(twisted, gt, SIZE * [1, 1, 2], SIZE * [1, 1, 2], MUG, MUG, 1, mode=mode)
        mixed = M.compute_3d_iou(twisted, gt, SIZE * [1, 1, 2], SIZE * [1, 1, 2], BOTTLE, CAN, 1, mode=mode)
        assert hidden == pytest.approx(1.0, abs=1e-9) and shown == pytest.approx(laptop) and mixed == pytest.approx(laptop)


def test_iou_none_and_bad_inputs():
    assert M.compute_3d_iou(None, srt(), SIZE, SIZE, 1, 1, 1) == -1
    with pytest.raises(ValueError, match="mode"):
        M.compute_3d_iou(srt(), srt(), SIZE, SIZE, 1, 1, 1, mode="fast")
    with pytest.raises(ValueError, match="sRT_2"):
        M.compute_3d_iou(srt(), np.eye(3), SIZE, SIZE, 1, 1, 1)
    with pytest.raises(ValueError, match="class_id_1"):
        M.compute_3d_iou(srt(), srt(), SIZE, SIZE, 9, 1, 1)


# ---------------------------------------------------------------------------------------- pose errors
def test_rotation_and_translation_errors():
    R = G.rot_x(0.3) @ G.rot_z(0.2)
    gt = srt(R, (0.0, 0.1, 0.8), 0.3)
    pred = srt(R @ G.rot_y(np.radians(50)), (0.03, 0.1, 0.8), 0.25)  # scale differs: irrelevant
    for cls in (BOTTLE, BOWL, CAN):
        theta, shift = M.compute_rt_errors(pred, gt, cls, 1)
        assert theta == pytest.approx(0.0, abs=1e-5) and shift == pytest.approx(3.0)
    assert M.compute_rt_errors(pred, gt, CAMERA, 1)[0] == pytest.approx(50.0)
    assert M.compute_rt_errors(pred, gt, MUG, 0)[0] == pytest.approx(0.0, abs=1e-5)
    assert M.compute_rt_errors(pred, gt, MUG, 1)[0] == pytest.approx(50.0)
    tilted = srt(R @ G.rot_x(np.radians(20)), (0.0, 0.1, 0.8), 0.3)  # a tilt of the axis counts for a bottle
    assert M.compute_rt_errors(tilted, gt, BOTTLE, 1)[0] == pytest.approx(20.0, abs=1e-6)
    bad = gt.copy()
    bad[3, 0] = 0.1
    with pytest.raises(ValueError, match="bottom row"):
        M.compute_rt_errors(bad, gt, CAMERA, 1)


# ------------------------------------------------------------------------------------------------- AP
def test_ap_of_a_known_match_list():
    # ranks by score: TP, FP, TP, FP, TP with 4 ground truths
    # precision 1, 1/2, 2/3, 1/2, 3/5; interpolated at the recall steps 1/4, 2/4, 3/4: 1, 2/3, 3/5
    matches = np.array([1, -1, 0, -1, 2])
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    expected = 0.25 * 1 + 0.25 * (2 / 3) + 0.25 * 0.6
    ap, acc = M.compute_ap_and_acc(matches, scores, np.zeros(4))
    assert ap == pytest.approx(expected, rel=1e-6) and acc == pytest.approx(0.6)
    perm = np.random.default_rng(0).permutation(5)  # the order given does not matter, the scores do
    assert M.compute_ap_and_acc(matches[perm], scores[perm], np.zeros(4))[0] == pytest.approx(expected, rel=1e-6)
    # TP, FP, FP, TP, TP: the raw precision rises again (1/2 -> 3/5); interpolation uses 3/5 at recall 2/4
    ap, acc = M.compute_ap_and_acc([0, -1, -1, 1, 2], scores, np.zeros(4))
    assert ap == pytest.approx(0.25 * (1 + 0.6 + 0.6), rel=1e-6) and acc == pytest.approx(0.6)
    assert M.compute_ap_and_acc([0, 1], [0.5, 0.4], np.zeros(2)) == (1.0, 1.0)
    assert M.compute_ap_and_acc([], [], np.zeros(3))[0] == 0.0
    assert np.isnan(M.compute_ap_and_acc([-1], [0.5], np.zeros(0))[0])


# ------------------------------------------------------------------------------------------------ mAP
def make_image(rng, classes, hidden_handle=False):
    """A result dict whose predictions are the ground truth (scores random)."""
    n = len(classes)
    RTs = np.stack([srt(G.random_rotation(rng), rng.uniform([-0.2, -0.2, 0.6], [0.2, 0.2, 1.2]),
                        rng.uniform(0.1, 0.3)) for _ in range(n)])
    scales = rng.uniform(0.3, 0.7, size=(n, 3))
    hv = np.array([0 if (c == MUG and hidden_handle) else 1 for c in classes])
    return {"gt_class_ids": np.array(classes), "gt_RTs": RTs, "gt_scales": scales, "gt_handle_visibility": hv,
            "pred_class_ids": np.array(classes), "pred_RTs": RTs.copy(), "pred_scales": scales.copy(),
            "pred_scores": rng.uniform(0.5, 1.0, size=n)}


@pytest.fixture(scope="module")
def perfect_results():
    rng = np.random.default_rng(0)
    return [make_image(rng, [1, 2, 3, 4, 5, 6]), make_image(rng, [6, 1, 3], hidden_handle=True),
            make_image(rng, [2, 4, 5, 0])]


def test_ground_truth_as_predictions_scores_100(perfect_results):
    for mode in ("nocs", "exact"):
        summary = M.evaluate_results(perfect_results, iou_mode=mode, progress=False)
        assert set(summary) == set(M.SUMMARY_KEYS) | {"per_class"}
        assert set(summary["per_class"]) == set(G.CATEGORY_NAMES)
        for row in [summary] + list(summary["per_class"].values()):
            for k in M.SUMMARY_KEYS:
                assert row[k] == pytest.approx(100.0), (mode, k)


def test_output_shapes_and_layout(perfect_results):
    t = M.DEFAULT_THRESHOLDS
    iou_aps, pose_aps, iou_acc, pose_acc = M.nocs_map(perfect_results, t["degree"], t["shift"], t["iou"],
                                                      progress=False)
    assert iou_aps.shape == iou_acc.shape == (8, 101)
    assert pose_aps.shape == pose_acc.shape == (8, 62, 22)
    assert np.all(iou_aps[0] == 0) and np.all(pose_aps[0] == 0)  # background row
    assert np.allclose(iou_aps[-1], iou_aps[1:7].mean(axis=0))
    assert np.allclose(pose_aps[-1], pose_aps[1:7].mean(axis=0))
    assert np.allclose(iou_aps[1:7, 1:100], 1.0)  # every box matched for 0 < threshold < 1
    assert np.all(iou_aps[1:7, -1] == 0)  # IoU > 1 is impossible
    assert np.allclose(pose_aps[1:7, 1:, 1:], 1.0)
    np.testing.assert_array_equal(t["iou"], [i / 100 for i in range(101)])
    with pytest.raises(ValueError):
        t["iou"][0] = 1.0  # read-only


def test_false_positives_give_the_hand_computed_ap(perfect_results):
    t = M.DEFAULT_THRESHOLDS
    results = [dict(r) for r in perfect_results]
    cans = [(k, i) for k, r in enumerate(results) for i, c in enumerate(r["gt_class_ids"]) if c == CAN]
    assert len(cans) == 2
    top = max(results[k]["pred_scores"][i] for k, i in cans)
    low = min(results[k]["pred_scores"][i] for k, i in cans)
    far = srt(np.eye(3), (0.0, 0.0, 3.0), 0.2)  # overlaps nothing

    def with_fp(score):
        rs = [dict(r) for r in results]
        r = rs[0]
        for key, extra in (("pred_class_ids", CAN), ("pred_RTs", far), ("pred_scales", np.ones(3) * 0.5),
                           ("pred_scores", score)):
            r[key] = np.concatenate([r[key], np.asarray(extra)[None]])
        return rs

    # a false positive below every can: precision stays 1 up to full recall -> AP 100, accuracy 2/3
    iou_aps, pose_aps, iou_acc, _ = M.nocs_map(with_fp(low - 0.01), t["degree"], t["shift"], t["iou"],
                                               progress=False)
    s = M.summarize(iou_aps, pose_aps, t["iou"], t["degree"], t["shift"])
    assert s["per_class"]["can"]["iou50"] == pytest.approx(100.0)
    assert iou_acc[CAN, 50] == pytest.approx(2 / 3)
    # between the two cans: ranks TP, FP, TP -> AP = 1/2 * 1 + 1/2 * 2/3
    iou_aps, pose_aps, _, _ = M.nocs_map(with_fp((top + low) / 2), t["degree"], t["shift"], t["iou"],
                                         progress=False)
    s = M.summarize(iou_aps, pose_aps, t["iou"], t["degree"], t["shift"])
    for key in ("iou25", "iou50", "iou75"):
        assert s["per_class"]["can"][key] == pytest.approx(100 * (0.5 + 0.5 * 2 / 3), rel=1e-6)
        assert s[key] == pytest.approx((5 * 100 + 100 * (0.5 + 1 / 3)) / 6, rel=1e-6)
    # the false positive is not IoU-matched, so the pose matching never sees it
    assert s["per_class"]["can"]["5deg2cm"] == pytest.approx(100.0)


def test_pose_matching_is_greedy_in_score_order_nearest_first():
    # two bottles 3 cm apart; the better-scored prediction sits 1 cm from A (2 cm from B), the other 1 cm
    # on the far side of A. IoU matching gives pred 1 -> A and pred 2 -> B. At 2 cm, pose matching lets
    # pred 1 take A (its nearest), so pred 2 (4 cm from B) is a false positive: AP = 1/2 * 1 = 0.5.
    size = np.array([0.2, 0.2, 0.2])
    gt = np.stack([srt(t=(0.0, 0, 1)), srt(t=(0.03, 0, 1))])
    pred = np.stack([srt(t=(0.01, 0, 1)), srt(t=(-0.01, 0, 1))])
    r = {"gt_class_ids": np.array([BOTTLE, BOTTLE]), "gt_RTs": gt, "gt_scales": np.stack([size, size]),
         "gt_handle_visibility": np.ones(2), "pred_class_ids": np.array([BOTTLE, BOTTLE]), "pred_RTs": pred,
         "pred_scales": np.stack([size, size]), "pred_scores": np.array([0.9, 0.8])}
    iou_aps, pose_aps, _, pose_acc = M.nocs_map([r], [5], [2, 5], [0.1, 0.5], progress=False)
    assert iou_aps[BOTTLE, 0] == pytest.approx(1.0)
    assert pose_aps[BOTTLE, 0, 0] == pytest.approx(0.5) and pose_acc[BOTTLE, 0, 0] == pytest.approx(0.5)
    assert pose_aps[BOTTLE, 0, 1] == pytest.approx(1.0)  # at 5 cm both match


def reference_map(results, degrees, shifts, ious, pose_iou=0.1):
    """A plain, loop-by-loop restatement of the protocol (independent of the vectorised code)."""
    degrees, shifts = list(degrees) + [360], list(shifts) + [100]
    iou_ap, pose_ap = np.zeros((8, len(ious))), np.zeros((8, len(degrees), len(shifts)))
    for c in range(1, 7):
        iou_rows = {k: ([], [], 0) for k in range(len(ious))}
        pose_rows = {(a, b): ([], [], 0) for a in range(len(degrees)) for b in range(len(shifts))}
        for r in results:
            gi = [j for j in range(len(r["gt_class_ids"])) if r["gt_class_ids"][j] == c]
            pi = [i for i in range(len(r["pred_class_ids"])) if r["pred_class_ids"][i] == c]
            pi.sort(key=lambda i: -r["pred_scores"][i])
            hv = [r["gt_handle_visibility"][j] if c == MUG else 1 for j in gi]
            ov = np.array([[np.float32(M.compute_3d_iou(r["pred_RTs"][i], r["gt_RTs"][j], r["pred_scales"][i],
                                                        r["gt_scales"][j], c, c, hv[b])) for b, j in enumerate(gi)]
                           for i in pi]).reshape(len(pi), len(gi))
            matched_at_pose_iou = None
            for k, thr in enumerate(ious):
                taken, tp = set(), []
                for a in range(len(pi)):
                    hit = -1
                    for b in np.argsort(ov[a])[::-1]:
                        if b in taken:
                            continue
                        if ov[a, b] < thr:
                            break
                        if ov[a, b] > thr:
                            hit = b
                            taken.add(b)
                            break
                    tp.append(hit)
                flags, scores, n = iou_rows[k]
                iou_rows[k] = (flags + [h > -1 for h in tp], scores + [r["pred_scores"][i] for i in pi], n + len(gi))
                if thr == pose_iou:
                    matched_at_pose_iou = ([a for a in range(len(pi)) if tp[a] > -1], sorted(taken))
            keep_p, keep_g = matched_at_pose_iou
            err = {(a, b): M.compute_rt_errors(r["pred_RTs"][pi[a]], r["gt_RTs"][gi[b]], c, hv[b])
                   for a in keep_p for b in keep_g}
            for (da, d), (sb, s) in ((x, y) for x in enumerate(degrees) for y in enumerate(shifts)):
                taken, flags = set(), []
                for a in keep_p:
                    order = sorted(keep_g, key=lambda b: sum(err[(a, b)]))
                    hit = next((b for b in order if b not in taken and err[(a, b)][0] <= d and err[(a, b)][1] <= s), None)
                    if hit is not None:
                        taken.add(hit)
                    flags.append(hit is not None)
                f0, s0, n0 = pose_rows[(da, sb)]
                pose_rows[(da, sb)] = (f0 + flags, s0 + [r["pred_scores"][pi[a]] for a in keep_p], n0 + len(keep_g))
        for k, (flags, scores, n) in iou_rows.items():
            iou_ap[c, k] = M.compute_ap_and_acc(np.where(flags, 0, -1), scores, np.zeros(n))[0]
        for (a, b), (flags, scores, n) in pose_rows.items():
            pose_ap[c, a, b] = M.compute_ap_and_acc(np.where(flags, 0, -1), scores, np.zeros(n))[0]
    iou_ap[-1], pose_ap[-1] = iou_ap[1:7].mean(0), pose_ap[1:7].mean(0)
    return iou_ap, pose_ap


def test_nocs_map_agrees_with_a_plain_loop_implementation():
    rng = np.random.default_rng(3)
    results = []
    for _ in range(12):
        r = make_image(rng, list(rng.integers(1, 7, size=5)), hidden_handle=bool(rng.integers(2)))
        n = len(r["pred_class_ids"])
        keep = rng.random(n) > 0.2  # some objects missed
        for key in ("pred_class_ids", "pred_RTs", "pred_scales", "pred_scores"):
            r[key] = r[key][keep]
        for i in range(len(r["pred_RTs"])):  # noisy poses and sizes
            R, t, s = G.sim3_decompose(r["pred_RTs"][i])
            R = R @ G.rot_x(rng.normal(0, 0.08)) @ G.rot_y(rng.normal(0, 0.3))
            r["pred_RTs"][i] = G.sim3(R, t + rng.normal(0, 0.02, 3), s * rng.uniform(0.85, 1.15))
        dup = rng.integers(len(r["pred_RTs"]))  # a duplicate detection with a lower score
        for key in ("pred_class_ids", "pred_RTs", "pred_scales"):
            r[key] = np.concatenate([r[key], r[key][dup:dup + 1]])
        r["pred_scores"] = np.concatenate([r["pred_scores"], [0.2]])
        results.append(r)
    ious, degrees, shifts = [0.0, 0.1, 0.25, 0.5, 0.75], [5, 10, 20], [2, 5, 10]
    iou_aps, pose_aps, _, _ = M.nocs_map(results, degrees, shifts, ious, progress=False)
    ref_iou, ref_pose = reference_map(results, degrees, shifts, ious)
    np.testing.assert_allclose(iou_aps, ref_iou, atol=1e-12)
    np.testing.assert_allclose(pose_aps, ref_pose, atol=1e-12)
    assert 0.2 < iou_aps[-1, 3] < 0.99 and 0.05 < pose_aps[-1, 1, 1] < 0.99  # a non-trivial case


def test_a_class_without_ground_truth_is_nan_and_left_out_of_the_mean():
    rng = np.random.default_rng(1)
    results = [make_image(rng, [1, 2, 3, 4, 5])]  # no mug anywhere
    iou_aps, pose_aps, _, _ = M.nocs_map(results, [5], [5], [0.1, 0.5], progress=False)
    assert np.all(np.isnan(iou_aps[MUG])) and np.allclose(iou_aps[-1], 1.0)
    assert np.all(np.isnan(pose_aps[MUG])) and np.allclose(pose_aps[-1], 1.0)


def test_result_validation(perfect_results):
    t = M.DEFAULT_THRESHOLDS
    good = perfect_results[0]
    with pytest.raises(ValueError, match=r"results\[0\]\['gt_RTs'\]: expected shape \(6, 4, 4\), got \(6, 3, 4\)"):
        M.nocs_map([{**good, "gt_RTs": good["gt_RTs"][:, :3]}], t["degree"], t["shift"], t["iou"])
    with pytest.raises(ValueError, match=r"\['pred_scores'\]: expected shape \(6,\), got \(5,\)"):
        M.nocs_map([{**good, "pred_scores": good["pred_scores"][:5]}], t["degree"], t["shift"], t["iou"])
    missing = dict(good)
    del missing["gt_handle_visibility"]
    with pytest.raises(ValueError, match="gt_handle_visibility"):
        M.nocs_map([missing], t["degree"], t["shift"], t["iou"])
    with pytest.raises(ValueError, match="class ids"):
        M.nocs_map([{**good, "gt_class_ids": good["gt_class_ids"] + 3}], t["degree"], t["shift"], t["iou"])
    bad = good["pred_RTs"].copy()
    bad[2, 3, 3] = 2.0
    with pytest.raises(ValueError, match=r"pred_RTs'\]\[2\]: expected the bottom row"):
        M.nocs_map([{**good, "pred_RTs": bad}], t["degree"], t["shift"], t["iou"])
    with pytest.raises(ValueError, match="iou_pose_thres"):
        M.nocs_map([good], t["degree"], t["shift"], [0.25, 0.5])
    with pytest.raises(ValueError, match="list of result dicts"):
        M.nocs_map(good, t["degree"], t["shift"], t["iou"])
    empty = {k: [] for k in M.RESULT_KEYS}  # an image with nothing is fine
    assert M.nocs_map([empty, good], t["degree"], t["shift"], t["iou"], progress=False)[0].shape == (8, 101)


# -------------------------------------------------------------------------------------- tables/plots
def test_paper_constants_and_table():
    assert M.PAPER_TABLE1_CAMERA25["CenterSnap"]["iou50"] == 92.3
    assert M.PAPER_TABLE1_CAMERA25["CenterSnap-R"]["5deg5cm"] == 66.2
    cd = M.PAPER_TABLE2_CAMERA25_CD
    assert np.mean([cd[c] for c in G.CATEGORY_NAMES]) == pytest.approx(cd["mean"], abs=0.005)
    ours = {k: 50.0 for k in M.SUMMARY_KEYS}
    table = M.results_table_markdown(ours, {**ours, "iou50": 61.25})
    lines = table.splitlines()
    assert len(lines) == 6 and "IOU25" in lines[0] and "10°10cm" in lines[0]
    assert "| 93.2 | 92.3 | 63.0 | 69.5 | 79.5 | 87.9 |" in lines[2]
    assert "61.2" in lines[5] or "61.3" in lines[5]
    with pytest.raises(ValueError, match="iou25"):
        M.results_table_markdown({"iou50": 1.0})
    assert "0.29" in M.chamfer_table_markdown({"camera": 0.003})
    two = M.chamfer_table_markdown({"camera": 0.003}, title="direct", extra={"refined": {"camera": 0.002}})
    assert two.splitlines()[3].startswith("| direct |") and two.splitlines()[4].startswith("| refined | – | – | 0.20 |")


def test_plot_ap_curves(perfect_results):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from csnap_lib.viz.metrics_plots import plot_ap_curves

    t = M.DEFAULT_THRESHOLDS
    iou_aps, pose_aps, _, _ = M.nocs_map(perfect_results, t["degree"], t["shift"], t["iou"], progress=False)
    fig = plot_ap_curves(iou_aps, pose_aps, t["iou"], t["degree"], t["shift"], title="ground truth")
    try:
        axes = fig.axes
        assert len(axes) == 3 and all(len(ax.lines) == 7 for ax in axes)
        assert axes[0].lines[-1].get_linestyle() == "--"
        np.testing.assert_allclose(axes[1].lines[-1].get_ydata(), 100 * pose_aps[-1, :61, -1])
    finally:
        plt.close(fig)
    with pytest.raises(ValueError, match="pose_aps"):
        plot_ap_curves(iou_aps, pose_aps[:, :-1], t["iou"], t["degree"], t["shift"])


# -------------------------------------------------------------------------------------------- Chamfer
def test_chamfer_distance():
    a = np.zeros((1, 3))
    b = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    # a -> b: nearest squared 1; b -> a: (1 + 4) / 2
    assert M.chamfer_distance_np(a, b) == pytest.approx(1.0 + 2.5)
    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(300, 3)), rng.normal(size=(200, 3))
    d2 = ((p[:, None] - q[None]) ** 2).sum(-1)  # brute force
    assert M.chamfer_distance_np(p, q) == pytest.approx(d2.min(1).mean() + d2.min(0).mean(), rel=1e-9)
    assert M.chamfer_distance_np(p, p) == 0.0
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        M.chamfer_distance_np(p[:, :2], q)


def test_chamfer_per_category():
    rng = np.random.default_rng(1)
    gt = [10.0 * rng.normal(size=(50, 3)) for _ in range(3)]  # sparse: a small shift keeps the neighbours
    pred = [gt[0] + 0.0, gt[1] + [0.1, 0, 0], gt[2] + [0, 0.2, 0]]  # distances 0, 2 * 0.01, 2 * 0.04
    mean, per = M.chamfer_per_category(pred, gt, [1, 1, 6])
    assert set(per) == {"bottle", "mug"}
    assert per["bottle"] == pytest.approx(0.01, rel=1e-6) and per["mug"] == pytest.approx(0.08, rel=1e-6)
    assert mean == pytest.approx((0.01 + 0.08) / 2, rel=1e-6)  # over categories, not objects
    with pytest.raises(ValueError, match="equal counts"):
        M.chamfer_per_category(pred, gt[:2], [1, 1, 6])
    with pytest.raises(ValueError, match="background"):
        M.chamfer_per_category(pred, gt, [1, 0, 6])


def test_a_class_with_ground_truth_but_no_iou_match_has_pose_ap_0():
    """As object-deformnet: a class whose ground truth is never matched at IoU 0.1 scores pose AP 0, not NaN."""
    size = np.array([0.5, 0.7, 0.5]) / np.linalg.norm([0.5, 0.7, 0.5])
    gt = [G.sim3(np.eye(3), [0, 0, 1.0], 0.2), G.sim3(np.eye(3), [0.3, 0, 1.0], 0.3)]
    r = {"gt_class_ids": np.array([1, 5]), "gt_RTs": np.array(gt), "gt_scales": np.array([size, size]),
         "gt_handle_visibility": np.ones(2), "pred_class_ids": np.array([1, 5]),
         "pred_RTs": np.array([G.sim3(np.eye(3), [-0.5, 0, 1.0], 0.2), gt[1]]),
         "pred_scales": np.array([size, size]), "pred_scores": np.array([0.9, 0.8])}
    _, pose_aps, _, _ = M.nocs_map([r], [5], [5], [0.1, 0.5], progress=False)
    assert np.all(pose_aps[1] == 0) and np.allclose(pose_aps[-1], 0.5)
