"""The shape model (paper section 5): catalogue, measurements, build, save/load, synthesis, editing,
bad input. The fits are the simulated subjects' true heads (make-db's truth, generic topology) saved
as `facefit fit` outputs, so the fixture takes seconds; tools/bench_model.py measures real fits."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

N_SUBJECTS = 9


def _as_fit(truth_dir: Path, out: Path, confidence: float = 0.9, units: str = "mm") -> None:
    """Save a truth head as a `facefit fit` output (a random rigid pose, so normalisation matters)."""
    from facefit.generic import load_generic_head
    from facefit.io import read_mesh
    from facefit.mesh import apply_transform, procrustes
    from facefit.register.fit import FitResult

    head = load_generic_head()
    V = read_mesh(truth_dir / "head.ply").vertices
    hfv = apply_transform(procrustes(V, head.vertices), V)
    n = len(V)
    lm = {k: V[i] for k, i in head.points("landmarks").items()}
    report = {"confidence": {"value": confidence, "level": "high" if confidence >= 0.75 else "low", "reasons": []}}
    FitResult(V, head.faces, np.full((n, 2), np.nan), np.ones(n, bool), np.zeros(n), np.eye(4), hfv, lm,
              report).save(out, units=units)


@pytest.fixture(scope="session")
def model_fits(facefit_home, tmp_path_factory) -> Path:
    """A folder of N_SUBJECTS fits (one of low confidence) from a low-resolution simulated database."""
    from facefit.cli import main

    root = tmp_path_factory.mktemp("model")
    db = root / "db"
    assert main(["make-db", "--out", str(db), "--n", str(N_SUBJECTS), "--workers", "1", "--resolution", "low"]) == 0
    fits = root / "fits"
    for k, t in enumerate(sorted((db / "truth").iterdir())):
        _as_fit(t, fits / t.name, confidence=0.1 if k == 0 else 0.9)
    return fits


@pytest.fixture(scope="session")
def model_dir(model_fits, tmp_path_factory) -> Path:
    from facefit.cli import main

    out = tmp_path_factory.mktemp("built") / "model"
    assert main(["build-model", str(model_fits), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def model(model_dir):
    from facefit.model.shape_model import ShapeModel

    return ShapeModel.load(model_dir)


def test_catalogue_counts_and_table1():
    from facefit.model.anthropometry import load_catalog

    cat = load_catalog()
    counts = {f: sum(m.feature == f for m in cat) for f in ("eyes", "nose", "mouth", "chin")}
    assert counts == {"eyes": 13, "nose": 20, "mouth": 12, "chin": 7}
    assert {m.feature for m in cat} == {"eyes", "nose", "mouth", "chin", "ears"}
    assert {m.type for m in cat} == {"shortest", "axial", "tangential", "inclination", "angle"}
    for f in counts:  # every feature has every type
        assert {m.type for m in cat if m.feature == f} == {"shortest", "axial", "tangential", "inclination", "angle"}
    nose = sorted("-".join(sorted(m.landmarks)).replace("_l", "").replace("_r", "") for m in cat if m.feature == "nose")
    table1 = sorted("-".join(sorted(s.split("-"))) for s in [
        "mf-mf", "al-al", "sbal-sbal", "sbal-sn", "sn-prn", "en-se", "en-se", "al-prn", "al-mf", "n-sn", "n-prn",
        "al-prn", "al-sn", "n-prn", "sn-prn", "al-prn", "n-se-prn", "al-prn-al", "se-prn-sn", "prn-sn-ls"])
    assert nose == table1


def test_measurements_of_known_geometry():
    """Each type on a head we can reason about: the generic head, moved rigidly (invariant), a landmark
    moved along an axis (the axial distance changes by exactly that), and batch == single."""
    from facefit.generic import load_generic_head
    from facefit.mesh import apply_transform
    from facefit.model.anthropometry import Measurer, load_catalog

    head = load_generic_head()
    m = Measurer(load_catalog(), head)
    q = m.measure(head.vertices)
    assert np.isfinite(q).all() and (q > 0).all()
    T = np.eye(4)
    c, s = np.cos(0.7), np.sin(0.7)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = [100, -50, 7]
    assert np.allclose(m.measure(apply_transform(T, head.vertices)), q, atol=1e-8)
    # nose.height = (n - sn) . y in the head frame: move n up by 2 mm along the head frame's y
    V = head.vertices.copy()
    y = head.head_frame()[1, :3]
    V[head.points("landmarks")["n"]] += 2.0 * y
    q2 = m.measure(V)
    assert q2[m.index("nose.height")] == pytest.approx(q[m.index("nose.height")] + 2.0, abs=1e-9)
    assert np.allclose(m.measure_batch(np.stack([head.vertices, V])), np.stack([q, q2]))
    # a tangential distance is at least the straight one between its landmarks
    from facefit.model.anthropometry import measured_points

    lm = {n: head.vertices[i] for n, i in measured_points(head).items()}
    for meas in m.catalog:
        if meas.type == "tangential":
            a, b = meas.landmarks
            assert q[m.index(meas.name)] >= np.linalg.norm(lm[a] - lm[b]) - 1e-9


def test_build_leaves_low_confidence_out_and_round_trips(model_dir, model):
    from facefit.model.shape_model import ShapeModel

    meta = json.loads((model_dir / "model.json").read_text())
    assert len(meta["excluded"]) == 1 and "confidence" in meta["excluded"][0]["reason"]
    assert model.n_examples == N_SUBJECTS - 1
    for reg in model.regions.values():
        assert reg.variance_kept >= 0.98 - 1e-9 and 1 <= reg.k <= model.n_examples - 1
        assert np.allclose(reg.basis @ reg.basis.T, np.eye(reg.k), atol=1e-9)
    again = ShapeModel.load(model_dir)
    q = model.measurements[0]
    for name in model.regions:
        rows = model.regions[name].rows
        assert np.array_equal(again.region_shape(name, q[rows]), model.region_shape(name, q[rows]))


def test_interpolation_at_examples(model):
    """Eq. 8-12 interpolate: at an example's own measurements the model gives back its region (in the
    truncated basis, i.e. the example's projection)."""
    for name, reg in model.regions.items():
        for i in range(model.n_examples):
            got = model.region_shape(name, model.measurements[i, reg.rows])
            want = reg.shape(reg.coefficients[i])
            assert np.abs(got - want).max() < 1e-6


def test_held_out_error_is_finite(model_fits, tmp_path):
    """A model without one example synthesises that example's regions from its measurements with a finite
    per-vertex error, smaller than the spread of the population."""
    from facefit.model.common import model_config
    from facefit.model.heads import load_fits
    from facefit.model.shape_model import ShapeModel

    heads, ids, _ = load_fits(model_fits, 0.4, progress=False)
    m = ShapeModel.build(heads[1:], ids[1:], model_config())
    q = m.measure(heads[0])
    for name, reg in m.regions.items():
        err = np.linalg.norm(m.region_shape(name, q[reg.rows]) - heads[0][reg.vertices], axis=1).mean()
        spread = np.linalg.norm(heads[1:, reg.vertices] - reg.mean, axis=2).mean()
        assert np.isfinite(err) and err < 2.0 * spread


def test_control_hits_request_and_keeps_the_rest(model):
    """Refinement: the requested measurement within 1% of its range; the RBF alone is not asked to."""
    j = model.index("nose.width")
    value = float(np.percentile(model.measurements[:, j], 75))
    syn = model.synthesize({"nose.width": value})
    err = abs(syn.achieved["nose.width"] - value) / model.measurement_range[j]
    assert err < 0.01
    assert syn.edited == ("nose",) and "nose" in syn.moved
    # only the moved features and their blend zones moved
    moved = np.linalg.norm(syn.vertices - syn.start, axis=1) > 0
    zone = np.any([model.regions[r].blend.zone for r in syn.moved], axis=0)
    assert moved.any() and not moved[~zone].any()
    # the paper's RBF alone misses the request (8 examples span little); tools/bench_model.py measures how
    # far the other measurements move on a real-sized database
    alone = model.synthesize({"nose.width": value}, refine=False)
    assert abs(alone.achieved["nose.width"] - value) / model.measurement_range[j] > err


def test_start_edit_keeps_the_person_outside_the_blend_zone(model, model_dir, model_fits, tmp_path):
    from facefit.cli import main
    from facefit.io import read_mesh

    fit = sorted(model_fits.iterdir())[3]
    out = tmp_path / "edit"
    rc = main(["synthesize", str(model_dir), "--out", str(out), "--start", str(fit), "--set", "chin.height=%g" % float(np.median(
                   model.measurements[:, model.index("chin.height")]))])
    assert rc == 0
    assert {p.name for p in out.iterdir()} == {"head.ply", "landmarks.json", "measurements.json"}
    new = read_mesh(out / "head.ply").vertices
    old = read_mesh(fit / "fit.ply").vertices
    # only the edited feature (the chin) and its blend zone change: the features that move to keep their
    # measurements move only inside it (they used to move the head beyond it by up to a millimetre)
    zone = model.regions["chin"].blend.zone
    assert (~zone).sum() > 100
    assert np.abs(new[~zone] - old[~zone]).max() < 1e-5
    assert np.abs(new[zone] - old[zone]).max() > 1e-3
    doc = json.loads((out / "measurements.json").read_text())
    assert set(doc["requested"]) == {"chin.height"} and set(doc["achieved"]) == set(doc["targets"]) == set(model.names)
    j = model.index("chin.height")
    assert abs(doc["achieved"]["chin.height"] - doc["requested"]["chin.height"]) < 0.01 * model.measurement_range[j]


def test_start_in_cm_comes_back_in_its_frame_and_units(model, model_dir, model_fits, tmp_path):
    """A fit saved in cm, edited: head.ply and landmarks.json in cm, in the fit's own frame, and the
    same shape as the mm fit's edit."""
    from facefit.cli import main
    from facefit.io import read_mesh

    truth = model_fits.parent / "db" / "truth"
    name = sorted(model_fits.iterdir())[4].name
    _as_fit(truth / name, tmp_path / "cm_fit", units="cm")
    value = float(np.median(model.measurements[:, model.index("mouth.width")]))
    for src, out in ((model_fits / name, tmp_path / "mm_out"), (tmp_path / "cm_fit", tmp_path / "cm_out")):
        assert main(["synthesize", str(model_dir), "--out", str(out), "--start", str(src),
                     "--set", f"mouth.width={value}"]) == 0
    lm = json.loads((tmp_path / "cm_out" / "landmarks.json").read_text())
    assert lm["units"] == "cm"
    mm = read_mesh(tmp_path / "mm_out" / "head.ply").vertices
    cm = read_mesh(tmp_path / "cm_out" / "head.ply", units="cm").vertices
    assert np.abs(mm - cm).max() < 1e-3
    assert np.allclose(np.array(lm["landmarks"]["prn"]) * 10.0,
                       json.loads((tmp_path / "mm_out" / "landmarks.json").read_text())["landmarks"]["prn"], atol=1e-3)


def test_cli_measure_info_and_synthesize(model, model_dir, model_fits, tmp_path, capsys):
    from facefit.cli import main

    fit = sorted(model_fits.iterdir())[2]
    assert main(["measure", str(fit), "--model", str(model_dir)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["units"] == {"length": "mm", "angle": "deg"} and len(doc["measurements"]) == len(model.names) >= 52
    # the same head as a mesh in cm gives the same values
    from facefit.io import read_mesh, write_mesh

    write_mesh(tmp_path / "h.obj", read_mesh(fit / "fit.ply"), units="cm")
    assert main(["measure", str(tmp_path / "h.obj"), "--model", str(model_dir), "--units", "cm",
                 "--out", str(tmp_path / "m.json")]) == 0
    other = json.loads((tmp_path / "m.json").read_text())["measurements"]
    for k, v in doc["measurements"].items():
        assert other[k] == pytest.approx(v, abs=1e-3)
    assert main(["model-info", str(model_dir), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert set(info["regions"]) == {"eyes", "nose", "mouth", "chin"}
    m = info["measurements"]["nose.width"]
    assert m["feature"] == "nose" and m["type"] == "shortest" and m["unit"] == "mm" and m["min"] < m["max"]
    assert main(["synthesize", str(model_dir), "--out", str(tmp_path / "s"), "--set", "mouth.width=0.5",
                 "--normalised"]) == 0
    got = json.loads((tmp_path / "s" / "measurements.json").read_text())
    want = m_lo = info["measurements"]["mouth.width"]
    target = m_lo["min"] + 0.5 * (want["max"] - want["min"])
    assert got["requested"]["mouth.width"] == pytest.approx(target, abs=1e-2)
    assert abs(got["achieved"]["mouth.width"] - target) < 0.01 * (want["max"] - want["min"])


def test_export_eigenmeshes(model_dir, tmp_path, capsys):
    from facefit.cli import main

    out = tmp_path / "eig"
    assert main(["model-info", str(model_dir), "--export-eigenmeshes", str(out)]) == 0
    assert (out / "eigenmeshes.png").stat().st_size > 1000
    assert (out / "nose" / "mean.ply").is_file() and (out / "nose" / "pc01_plus3sd.ply").is_file()


@pytest.mark.parametrize("argv,needle", [
    (["synthesize", "{m}", "--out", "{o}", "--set", "nose.widht=30"], "did you mean nose.width"),
    (["synthesize", "{m}", "--out", "{o}", "--set", "nose.width=400"], "outside the database range"),
    (["synthesize", "{m}", "--out", "{o}", "--set", "nose.width"], "NAME=VALUE"),
    (["synthesize", "{m}", "--out", "{o}", "--set", "nose.width=2", "--normalised"], "outside [0, 1]"),
    (["synthesize", "{t}", "--out", "{o}"], "incomplete"),
    (["measure", "{bad}", "--model", "{m}"], "topology"),
])
def test_bad_input_one_line_exit_2(model_dir, tmp_path, capsys, argv, needle):
    from facefit.cli import main
    from facefit.io import write_mesh
    from facefit.mesh import Mesh

    broken = tmp_path / "broken"
    shutil.copytree(model_dir, broken)
    (broken / "arrays.npz").unlink()
    bad = tmp_path / "bad.ply"
    write_mesh(bad, Mesh(np.random.default_rng(0).normal(size=(50, 3)) * 50, np.array([[0, 1, 2]])))
    out = tmp_path / "out"
    argv = [a.format(m=model_dir, o=out, t=broken, bad=bad) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_too_few_fits_and_other_topology(model_fits, tmp_path, capsys):
    from facefit.cli import main

    few = tmp_path / "few"
    for p in sorted(model_fits.iterdir())[1:4]:
        shutil.copytree(p, few / p.name)
    assert main(["build-model", str(few), "--out", str(tmp_path / "m")]) == 2
    assert "too few" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()
    # a fit of another topology
    other = tmp_path / "other"
    shutil.copytree(model_fits, other)
    p = sorted(other.iterdir())[2] / "fit.npz"
    z = dict(np.load(p))
    z["faces"] = z["faces"][:-5]
    np.savez(p, **z)
    assert main(["build-model", str(other), "--out", str(tmp_path / "m")]) == 2
    assert "topology" in capsys.readouterr().err
    # a fit whose report says it was made on another generic head (same topology)
    other2 = tmp_path / "other2"
    shutil.copytree(model_fits, other2)
    rp = sorted(other2.iterdir())[2] / "report.json"
    report = json.loads(rp.read_text())
    report["generic_head"] = "0123456789abcdef"
    rp.write_text(json.dumps(report))
    assert main(["build-model", str(other2), "--out", str(tmp_path / "m")]) == 2
    assert "another generic head" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def test_model_from_another_generic_head_is_refused(model_dir, tmp_path, capsys):
    from facefit.cli import main

    copy = tmp_path / "m"
    shutil.copytree(model_dir, copy)
    meta = json.loads((copy / "model.json").read_text())
    meta["generic_head"] = "0123456789abcdef"
    (copy / "model.json").write_text(json.dumps(meta))
    assert main(["model-info", str(copy)]) == 2
    assert "another generic head" in capsys.readouterr().err


def test_correlated_targets_follow_the_database(model):
    """--correlated: the unset measurements move by the database's regression on the set one, so a
    measurement perfectly correlated with it moves in proportion; the request itself is exact."""
    j = model.index("nose.width")
    q0 = model.measure(model.mean_head)
    value = float(np.percentile(model.measurements[:, j], 80))
    target = model.correlated_change(q0, {"nose.width": value})
    assert target[j] == value
    C = np.cov(model.measurements, rowvar=False)
    want = q0 + C[:, j] / C[j, j] * (value - q0[j])
    assert np.allclose(target, want, rtol=1e-6, atol=1e-6)
    syn = model.synthesize({"nose.width": value}, correlated=True)
    assert abs(syn.achieved["nose.width"] - value) < 0.01 * model.measurement_range[j]
    assert syn.requested["nose.alar_base_width"] == pytest.approx(target[model.index("nose.alar_base_width")])


def test_build_from_a_database_layout(model_fits, tmp_path, capsys):
    """INPUT may be a database: its fits/ folder is read (the catalog marks a database)."""
    from facefit.cli import main
    from facefit.pipeline.layout import DatabaseLayout

    db = DatabaseLayout(tmp_path / "db")
    shutil.copytree(model_fits, db.fits)
    db.catalog.write_bytes(b"")
    assert main(["build-model", str(db.root), "--out", str(db.model)]) == 0
    assert "8 fits (1 left out)" in capsys.readouterr().out
    assert (db.model / "model.json").is_file()


def test_ears_region_beyond_the_paper(model, model_fits):
    """A model with an ears region (both ears' vertex sets) controls the ears' measurements; the default
    model refuses them clearly."""
    import dataclasses

    from facefit.errors import FacefitError
    from facefit.model.common import model_config
    from facefit.model.heads import load_fits
    from facefit.model.shape_model import ShapeModel

    with pytest.raises(FacefitError, match="no region for"):
        model.synthesize({"ears.length_l": float(np.median(model.measurements[:, model.index("ears.length_l")]))})
    cfg = dataclasses.replace(model_config(), regions=("eyes", "nose", "mouth", "chin", "ears"))
    heads, ids, _ = load_fits(model_fits, cfg.min_confidence, progress=False)
    m = ShapeModel.build(heads, ids, cfg)
    j = m.index("ears.length_l")
    value = float(np.percentile(m.measurements[:, j], 70))
    syn = m.synthesize({"ears.length_l": value})
    assert syn.edited == ("ears",)
    assert abs(syn.achieved["ears.length_l"] - value) < 0.01 * m.measurement_range[j]


# -- the commands as another program drives them (regressions of the QA pass) ---------------------------


def test_mesh_units_are_read_from_the_file_and_a_wrong_unit_is_refused(model_dir, model_fits, tmp_path, capsys):
    """A head written in cm is measured right without --units (the file declares them); --units mm on it is
    refused (it used to be measured 10 times small without a word)."""
    from facefit.cli import main
    from facefit.io import read_mesh, write_mesh

    fit = sorted(model_fits.iterdir())[2]
    assert main(["measure", str(fit), "--model", str(model_dir)]) == 0
    want = json.loads(capsys.readouterr().out)["measurements"]
    for ext in ("ply", "obj"):
        write_mesh(tmp_path / f"h.{ext}", read_mesh(fit / "fit.ply"), units="cm")
        assert main(["measure", str(tmp_path / f"h.{ext}"), "--model", str(model_dir)]) == 0
        got = json.loads(capsys.readouterr().out)["measurements"]
        assert max(abs(got[k] - v) for k, v in want.items()) < 1e-3
    assert main(["measure", str(tmp_path / "h.obj"), "--model", str(model_dir), "--units", "mm"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--units cm" in err and len(err.splitlines()) == 1


def test_synthesize_outputs_match_the_contract(model, model_dir, model_fits, tmp_path, capsys):
    """landmarks.json as `fit` writes it (same keys, same names); measurements.json: requested = what was
    asked, achieved (and targets) every measurement; a synthesize folder is a HEAD and a --start."""
    from facefit.cli import main

    fit = sorted(model_fits.iterdir())[3]
    value = float(np.median(model.measurements[:, model.index("nose.width")]))
    out = tmp_path / "s"
    assert main(["synthesize", str(model_dir), "--out", str(out), "--set", f"nose.width={value}"]) == 0
    lm, fit_lm = (json.loads((p / "landmarks.json").read_text()) for p in (out, fit))
    assert set(lm) == set(fit_lm) == {"units", "landmarks"} and set(lm["landmarks"]) == set(fit_lm["landmarks"])
    doc = json.loads((out / "measurements.json").read_text())
    assert doc["requested"] == {"nose.width": pytest.approx(value)}
    assert set(doc["achieved"]) == set(doc["targets"]) == set(model.names)
    assert doc["units"] == {"length": "mm", "angle": "deg"}
    # the synthesized folder measured, and edited again
    capsys.readouterr()
    assert main(["measure", str(out), "--model", str(model_dir)]) == 0
    assert json.loads(capsys.readouterr().out)["measurements"]["nose.width"] == pytest.approx(
        doc["achieved"]["nose.width"], abs=1e-3)
    assert main(["synthesize", str(model_dir), "--out", str(tmp_path / "again"), "--start", str(out),
                 "--set", f"nose.width={value + 1}"]) == 0


def test_params_from_measure_asks_only_what_was_edited(model, model_dir, model_fits, tmp_path, capsys):
    """measure -> edit one value -> synthesize --params with that person as --start: one request (a whole
    measure output, ears included, used to be refused: the model has no ears region)."""
    from facefit.cli import main

    fit = sorted(model_fits.iterdir())[4]
    params = tmp_path / "p.json"
    assert main(["measure", str(fit), "--model", str(model_dir), "--out", str(params)]) == 0
    doc = json.loads(params.read_text())
    j = model.index("mouth.width")
    doc["measurements"]["mouth.width"] = float(np.median(model.measurements[:, j]))
    params.write_text(json.dumps(doc))
    out = tmp_path / "s"
    assert main(["synthesize", str(model_dir), "--out", str(out), "--start", str(fit), "--params", str(params)]) == 0
    got = json.loads((out / "measurements.json").read_text())
    assert set(got["requested"]) == {"mouth.width"}
    assert abs(got["achieved"]["mouth.width"] - doc["measurements"]["mouth.width"]) < 0.01 * model.measurement_range[j]
    # --set wins over the file
    assert main(["synthesize", str(model_dir), "--out", str(tmp_path / "s2"), "--start", str(fit), "--params",
                 str(params), "--set", f"mouth.width={model.measurement_max[j]}"]) == 0
    assert json.loads((tmp_path / "s2" / "measurements.json").read_text())["requested"] == {
        "mouth.width": pytest.approx(model.measurement_max[j])}


@pytest.mark.parametrize("argv,needle", [
    (["synthesize", "{m}", "--out", "{o}", "--start", "{m}"], "is a shape model folder, not a head"),
    (["measure", "{fit}", "--model", "{fit}"], "not a shape model"),
    (["model-info", "{damaged}"], "damaged"),
    (["synthesize", "{damaged}", "--out", "{o}"], "damaged"),
    (["synthesize", "{m}", "--out", "{o}", "--set", "nose.width=nan", "--normalised"], "finite"),
    (["synthesize", "{m}", "--out", "{o}", "--set", "nose.width=nan"], "finite"),
    (["synthesize", "{m}", "--out", "{o}", "--params", "{nested}"], "must be a number"),
    (["synthesize", "{other}", "--out", "{o}"], "format version"),
])
def test_more_bad_input_one_line_exit_2(model_dir, model_fits, tmp_path, capsys, argv, needle):
    from facefit.cli import main

    damaged = tmp_path / "damaged"
    shutil.copytree(model_dir, damaged)
    (damaged / "arrays.npz").write_bytes((model_dir / "arrays.npz").read_bytes()[:1000])  # a truncated copy
    other = tmp_path / "other"
    shutil.copytree(model_dir, other)
    meta = json.loads((other / "model.json").read_text())
    meta["version"] = 99
    (other / "model.json").write_text(json.dumps(meta))
    nested = tmp_path / "nested.json"
    nested.write_text(json.dumps({"measurements": {"nose.width": {"a": list(range(50))}}}))
    out = tmp_path / "out"
    fit = sorted(model_fits.iterdir())[2]
    argv = [a.format(m=model_dir, o=out, fit=fit, damaged=damaged, nested=nested, other=other) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and len(err) < 300
    assert not out.exists()


def test_model_json_path_names_its_folder(model_dir, capsys):
    from facefit.cli import main

    assert main(["model-info", str(model_dir / "model.json"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) >= {"regions", "measurements"}
    for m in doc["measurements"].values():
        assert set(m) >= {"feature", "type", "unit", "landmarks", "min", "max"} and m["min"] <= m["max"]


def test_output_folders_are_checked_before_the_work(model_dir, model_fits, tmp_path, capsys):
    """build-model, synthesize and model-info --export-eigenmeshes check --out with the toolkit's one
    check (pipeline.cache.check_writable_folder, marker): a file, or a user's non-empty folder, is
    refused at once and kept as it was; the command's own earlier output is replaced; a new folder
    appears only when the work succeeds."""
    from facefit.cli import main

    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "keep.txt").write_text("mine")
    cases = [["build-model", str(model_fits), "--out", "{o}"], ["synthesize", str(model_dir), "--out", "{o}"],
             ["model-info", str(model_dir), "--export-eigenmeshes", "{o}"]]
    for argv in cases:
        for out, needle in ((a_file, "is a file"), (mine, "not a folder this command wrote")):
            assert main([a.format(o=out) for a in argv]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and needle in err[0], err
        assert a_file.read_text() == "x" and sorted(p.name for p in mine.iterdir()) == ["keep.txt"]
    syn = tmp_path / "deeper" / "syn"  # parents made by the writer, once the work is done
    assert main(["synthesize", str(model_dir), "--out", str(syn)]) == 0
    assert main(["synthesize", str(model_dir), "--out", str(syn), "--set", "nose.width=30"]) == 0  # its own folder
    assert (syn / "measurements.json").is_file()
    capsys.readouterr()


def test_measurements_use_the_generic_heads_own_frame_batched():
    """anthropometry measures in generic.head_frame_rotations' frames, batched over heads: each the
    frame GenericHead.head_frame gives that head alone."""
    from facefit.generic import head_frame_rotations, load_generic_head

    head = load_generic_head()
    lm = head.points("landmarks")
    rng = np.random.default_rng(3)
    heads = head.vertices[None] + rng.normal(0, 4.0, (5,) + head.vertices.shape)
    R, origin = head_frame_rotations(*(heads[:, lm[n]] for n in ("t_l", "t_r", "or_l", "or_r")))
    for k in range(5):
        T = head.head_frame(heads[k])
        np.testing.assert_allclose(R[k], T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(-R[k] @ origin[k], T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(R[k] @ R[k].T, np.eye(3), atol=1e-12)
