"""The generic head and its committed annotations (facefit/data/*.json)."""
import numpy as np
import pytest

from facefit import makehuman as mh
from facefit.errors import FacefitError
from facefit.generic import head_frame_from_landmarks, load_generic_head
from facefit.mesh import apply_transform, boundary_loops, connected_components, edges_unique

LANDMARKS = {
    "n", "se", "g", "prn", "sn", "ls", "li", "sto", "sl", "pg", "gn", "v",
    "en_l", "en_r", "ex_l", "ex_r", "ch_l", "ch_r", "al_l", "al_r", "sbal_l", "sbal_r", "mf_l", "mf_r",
    "ps_l", "ps_r", "pi_l", "pi_r", "cph_l", "cph_r", "go_l", "go_r", "t_l", "t_r", "or_l", "or_r", "zy_l", "zy_r",
}
MIDLINE = {"n", "se", "g", "prn", "sn", "ls", "li", "sto", "sl", "pg", "gn", "v"}
GROUP_SIZES = {"brow": 20, "eye": 16, "nose": 12, "mouth": 20, "outline": 15}


@pytest.fixture(scope="module")
def head():
    return load_generic_head()


@pytest.fixture(scope="module")
def lm(head):
    return head.landmark_positions()


def _mirror_head(head):
    """(n,) head index of each head vertex's mirror partner (-1 for added vertices)."""
    lut = head._base_to_head()
    mirror = mh.mirror_map()
    out = np.full(head.n_vertices, -1)
    ok = head.base_index >= 0
    out[ok] = lut[mirror[head.base_index[ok]]]
    return out


def _mirror_name(name):
    for a, b in (("_l", "_r"), ("_r", "_l")):
        if name.endswith(a):
            return name[: -len(a)] + b
        if f"_{a[1]}_" in name:
            return name.replace(f"_{a[1]}_", f"_{b[1]}_")
    return None


def test_head_one_boundary_loop_and_edge_manifold(head):
    loops = boundary_loops(head.faces)
    assert len(loops) == 1  # the neck
    assert head.vertices[loops[0], 1].max() < np.percentile(head.vertices[:, 1], 20)
    e = np.sort(head.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), 1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert counts.max() <= 2
    assert len(edges_unique(head.faces)) == len(counts)


def test_counts_and_names(head):
    lm = head.points("landmarks")
    assert set(lm) == LANDMARKS and len(lm) == 38
    fp = head.points("feature_points")
    assert len(fp) == 83
    for prefix, size in GROUP_SIZES.items():
        assert sum(n.startswith(prefix + "_") for n in fp) == size, prefix
    assert len(set(fp.values())) == 83, "feature points must be distinct vertices (the RBF needs distinct centres)"
    ep = head.points("ear_points")
    left = {n[6:] for n in ep if n.startswith("ear_l_")}
    right = {n[6:] for n in ep if n.startswith("ear_r_")}
    assert len(ep) == 28 and left == right and len(left) == 14
    assert len(set(ep.values())) == 28
    assert set(head.region_names()) == {"eyes", "nose", "mouth", "chin"}


def test_indices_on_head(head):
    for kind in ("landmarks", "feature_points", "ear_points"):
        idx = np.array(list(head.points(kind).values()))
        assert ((idx >= 0) & (idx < head.n_vertices)).all()
    for r in head.region_names():
        assert len(head.region(r)) > 0


def test_bad_annotation_is_reported(head):
    cut_away = int(np.nonzero(head._base_to_head() < 0)[0][0])  # a base vertex below the neck cut
    with pytest.raises(FacefitError):
        head.head_index([cut_away])
    with pytest.raises(FacefitError):
        head.region("forehead")
    with pytest.raises(FacefitError):
        head.ear_vertices("x")


@pytest.mark.parametrize("kind", ["landmarks", "feature_points", "ear_points"])
def test_mirror_consistency(head, kind):
    pts = head.points(kind)
    mirror = _mirror_head(head)
    X = head.vertices
    for name, i in pts.items():
        other = _mirror_name(name)
        if other is not None and other in pts:
            assert mirror[i] == pts[other], f"{name} is not the mirror of {other}"
        elif kind == "landmarks":
            assert name in MIDLINE
            assert mirror[i] == i or abs(X[i, 0]) < 1.0, f"{name} is not on the midline"
    if kind == "feature_points":
        # paired groups mirror index by index; nose, mouth and outline mirror into themselves
        for name, i in pts.items():
            assert mirror[i] in set(pts.values()), f"the mirror of {name} is no feature point"


def test_anatomical_order(head, lm):
    x, y, z = (lambda k: abs(lm[k][0])), (lambda k: lm[k][1]), (lambda k: lm[k][2])
    for s in "lr":
        assert x(f"en_{s}") < x(f"ex_{s}")
        assert x(f"ch_{s}") > x(f"cph_{s}")
        assert x(f"al_{s}") > x(f"sbal_{s}") - 1.0
        assert y(f"ps_{s}") > y(f"pi_{s}")
        assert y(f"or_{s}") < y(f"pi_{s}")
        assert z(f"t_{s}") < z(f"ex_{s}") - 40
        assert y(f"go_{s}") < y(f"ch_{s}") and z(f"go_{s}") < z(f"ch_{s}") - 20
        assert x(f"mf_{s}") < x(f"en_{s}")
    assert lm["prn"][2] == max(p[2] for p in lm.values())
    assert y("sn") < y("prn") and y("n") > y("prn") and y("se") < y("n")
    assert y("ls") > y("sto") > y("li") > y("sl") > y("pg") > y("gn")
    face = [k for k in lm if k not in ("v",)]
    assert min(face, key=y) == "gn"
    assert max(lm, key=y) == "v"
    assert x("zy_l") == max(x(k) for k in face if not k.startswith("t_"))
    assert lm["zy_l"][0] > 0 and lm["en_l"][0] > 0  # _l is the subject's left (x > 0)


def _segments_cross(p, q):
    """True when 2D segments p=(a,b), q=(c,d) properly intersect."""
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    a, b = p
    c, d = q
    return orient(a, b, c) * orient(a, b, d) < 0 and orient(c, d, a) * orient(c, d, b) < 0


def test_feature_polylines_ordered(head):
    groups = head.groups("feature_points")
    fp = head.points("feature_points")
    assert sum(len(v) for v in groups.values()) == 83
    assert set(sum(groups.values(), [])) == set(fp)
    for g in ("eye_l", "eye_r", "brow_l", "brow_r", "mouth_outer", "mouth_inner"):
        P = head.vertices[[fp[n] for n in groups[g]]][:, :2]  # front view (x, y)
        segs = [(P[i], P[(i + 1) % len(P)]) for i in range(len(P))]
        for i in range(len(segs)):
            for j in range(i + 2, len(segs)):
                if i == 0 and j == len(segs) - 1:
                    continue
                assert not _segments_cross(segs[i], segs[j]), f"{g} polyline crosses itself"
    out = head.vertices[[fp[n] for n in groups["outline"]]]
    assert (out[:7, 0] < 0).all() and (out[8:, 0] > 0).all(), "outline runs from the subject's right to left"
    assert (np.diff(out[:8, 1]) < 0).all() and (np.diff(out[7:, 1]) > 0).all(), "outline goes down to the chin"


def test_regions_disjoint_and_connected(head):
    sets = {r: head.region(r) for r in head.region_names()}
    allv = np.concatenate(list(sets.values()))
    assert len(np.unique(allv)) == len(allv), "regions overlap"
    for r, idx in sets.items():
        # connected through mesh edges with both ends in the region
        e = edges_unique(head.faces)
        mask = np.zeros(head.n_vertices, bool)
        mask[idx] = True
        e = e[mask[e].all(1)]
        f = np.concatenate([e, e[:, :1]], 1)  # edges as degenerate triangles
        labels = connected_components(head.n_vertices, f)[idx]
        if r == "eyes":  # documented: one connected piece per side, the bridge belongs to the nose
            x = head.vertices[idx, 0]
            assert (x > 0).any() and (x < 0).any()
            for side in (x > 0, x < 0):
                assert len(np.unique(labels[side])) == 1
            assert len(np.unique(labels)) == 2
        else:
            assert len(np.unique(labels)) == 1, f"region {r} is not connected"
        assert len(idx) < 0.3 * head.n_vertices, f"region {r} is most of the head"
    lm = head.landmark_positions()
    V = head.vertices
    assert np.isin(head.points("landmarks")["prn"], sets["nose"])
    assert np.isin(head.points("landmarks")["ls"], sets["mouth"])
    assert np.isin(head.points("landmarks")["pg"], sets["chin"])
    assert V[sets["eyes"], 1].min() > lm["sn"][1]


def test_ear_points_in_ear_box(head):
    ep = head.points("ear_points")
    for side in "lr":
        lo, hi = head.ear_box(side)
        assert (hi - lo).min() > 5 and (hi - lo).max() < 90
        P = head.vertices[[i for n, i in ep.items() if n.startswith(f"ear_{side}_")]]
        assert ((P >= lo - 1e-9) & (P <= hi + 1e-9)).all()
        assert np.sign(lo[0]) == (1 if side == "l" else -1)


def test_head_frame(head, lm):
    T = head.head_frame()
    R = T[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
    t = apply_transform(T, np.stack([lm["t_l"], lm["t_r"]]))
    assert np.allclose(t[:, 1:], 0, atol=1e-9) and t[0, 0] > 0 and np.isclose(t[0, 0], -t[1, 0])
    fh = apply_transform(T, np.stack([lm[k] for k in ("t_l", "t_r", "or_l", "or_r")]))
    assert np.ptp(fh[:, 1]) < 1.0
    prn = apply_transform(T, lm["prn"][None])[0]
    v = apply_transform(T, lm["v"][None])[0]
    assert prn[2] > 50 and v[1] > 80
    # moving the head moves the frame with it
    Q = np.eye(4)
    Q[:3, :3] = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    Q[:3, 3] = [10, -20, 30]
    moved = apply_transform(Q, head.vertices)
    assert np.allclose(head.head_frame(moved) @ Q, T, atol=1e-9)
    with pytest.raises(FacefitError):
        head_frame_from_landmarks({"t_l": np.zeros(3)})


def test_cylinder(head, lm):
    c = head.cylinder()
    assert set(c) == {"axis_point", "axis_dir", "seam_dir"}
    assert np.isclose(np.linalg.norm(c["axis_dir"]), 1) and np.isclose(np.linalg.norm(c["seam_dir"]), 1)
    assert abs(c["axis_dir"] @ c["seam_dir"]) < 1e-9
    assert c["axis_dir"][1] > 0.9 and c["seam_dir"][2] < -0.9  # up; seam at the back of the head
    assert np.allclose(c["axis_point"], 0.5 * (lm["t_l"] + lm["t_r"]))


def test_glabella_zygion_gonion_placement(head, lm):
    """g just above n between the brows; zy on the arch at the orbitale's height; go at the jaw angle."""
    fp = head.points("feature_points")
    V = head.vertices
    brow_top = max(V[i, 1] for n, i in fp.items() if n.startswith("brow_"))
    assert 5.0 <= lm["g"][1] - lm["n"][1] <= 20.0, "g is the glabella, 10-20 mm above the nasion"
    assert lm["g"][1] <= brow_top + 5.0, "g lies between the eyebrows, not high on the forehead"
    ear = np.concatenate([head.ear_vertices("l"), head.ear_vertices("r")])
    not_ear = np.ones(head.n_vertices, bool)
    not_ear[ear] = False
    for s in "lr":
        zy, t, orb, go, ch = (lm[f"{k}_{s}"] for k in ("zy", "t", "or", "go", "ch"))
        lo, hi = min(orb[1], t[1]), max(orb[1], t[1])
        assert lo - 8.0 <= zy[1] <= hi + 3.0, "zy lies about at the orbitale's height, not up at the temple"
        assert zy[2] > t[2] + 10.0 and zy[2] < lm[f"ex_{s}"][2], "zy is on the arch in front of the tragus"
        assert lm["gn"][1] < go[1] < ch[1]
        assert t[2] - 5.0 < go[2] < t[2] + 45.0, "go lies below the ear, not under the cheek"
        assert 0.6 < abs(go[0]) / abs(zy[0]) < 0.9, "bigonial / bizygomatic width as in adults"
        # go is on the jaw's outline in the front view: nothing in front of the ear much wider at its height
        slab = not_ear & (np.abs(V[:, 1] - go[1]) < 3.0) & (V[:, 2] > t[2]) & (np.sign(V[:, 0]) == np.sign(go[0]))
        assert np.abs(V[slab, 0]).max() - abs(go[0]) < 6.0, "go lies inside the face outline"


def test_eyebrow_shape(head, lm):
    """brow_<s>_k (upper contour) above brow_<s>_(9-k) (lower contour) by a brow's height, over the upper lid."""
    fp = head.points("feature_points")
    V = head.vertices
    for s in "lr":
        ps = lm[f"ps_{s}"][1]
        for k in range(5):
            up, low = V[fp[f"brow_{s}_{k:02d}"]], V[fp[f"brow_{s}_{9 - k:02d}"]]
            assert 4.0 <= up[1] - low[1] <= 15.0, f"brow_{s} column {k}: an eyebrow is 5-15 mm tall"
            assert abs(up[0] - low[0]) < 8.0, f"brow_{s} column {k} is not vertical"
            assert low[1] > ps + 2.0, "the brow's lower contour lies above the upper lid"
            assert up[1] < ps + 22.0, "the brow's upper contour is not up on the forehead"
        xs = [abs(V[fp[f"brow_{s}_{k:02d}"], 0]) for k in range(5)]
        assert (np.diff(xs) > 0).all(), "upper contour runs medial to lateral"


def test_region_extents(head, lm):
    """Fig. 5 features with a modest margin: eyes stop above the brows, the chin is the mentum only."""
    fp = head.points("feature_points")
    V = head.vertices
    brow_top = max(V[i, 1] for n, i in fp.items() if n.startswith("brow_"))
    eyes = V[head.region("eyes")]
    assert eyes[:, 1].max() <= brow_top + 8.0, "the eyes region runs up the forehead"
    assert eyes[:, 1].min() >= lm["or_l"][1] - 15.0, "the eyes region runs down the cheek"
    assert np.abs(eyes[:, 0]).max() <= abs(lm["ex_l"][0]) + 20.0
    chin_idx = head.region("chin")
    chin = V[chin_idx]
    assert np.abs(chin[:, 0]).max() <= abs(lm["ch_l"][0]) + 12.0, "the chin region runs along the jaw"
    assert chin[:, 1].max() < lm["li"][1], "the chin region starts below the lower lip"
    assert chin[:, 1].min() >= lm["gn"][1] - 10.0 and chin[:, 2].min() >= lm["gn"][2] - 25.0, \
        "the chin region runs under the jaw towards the neck"
    lmi = head.points("landmarks")
    assert np.isin([lmi["pg"], lmi["gn"]], chin_idx).all()
