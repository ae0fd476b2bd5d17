"""The out-of-distribution benchmark's pieces: disjoint target halves for the prior and the
population, a population drawn from one half, free-form variation of a given amplitude."""
from __future__ import annotations

import numpy as np
import pytest


def _prior_names(cfg):
    from facefit import makehuman as mh

    return [t for f in cfg["register"]["prior"]["folders"] for t in mh.list_targets(f)]


def test_halves_of_prior_and_population_are_disjoint(facefit_home):
    """The prior lists every target file of its folders, the population only its adult sliders: the
    halves must agree across both lists (a deal over each list's own names would overlap)."""
    from facefit import makehuman as mh
    from facefit.config import load_config
    from facefit.errors import FacefitError
    from facefit.synth.population import population_target_names

    cfg = load_config()
    prior, pop = _prior_names(cfg), population_target_names(cfg["synth"])
    for seed in (0, 3):
        pa, pb = set(mh.split_targets(prior, "a", seed)), set(mh.split_targets(prior, "b", seed))
        qa, qb = set(mh.split_targets(pop, "a", seed)), set(mh.split_targets(pop, "b", seed))
        assert not pa & pb and pa | pb == set(prior)
        assert not pa & qb and not pb & qa  # the prior of one half never holds the other half's targets
        assert len(qa) > 0.3 * len(pop) and len(qb) > 0.3 * len(pop)
        # a slider's targets (both directions, both sides) stay together
        assert ("nose/nose-trans-up" in pa) == ("nose/nose-trans-down" in pa)
    assert mh.split_targets(prior, "all") == tuple(prior)
    assert mh.split_targets(prior, "a", 0) != mh.split_targets(prior, "a", 1)
    with pytest.raises(FacefitError):
        mh.split_targets(prior, "c")


def test_population_half_uses_only_its_targets(facefit_home):
    from facefit import makehuman as mh
    from facefit.config import load_config
    from facefit.synth.population import (
        half_macro_weights,
        local_sliders,
        local_weights,
        macro_weights,
        population_target_names,
        sample_subject,
    )

    cfg = dict(load_config()["synth"], targets_half="b", targets_split_seed=0)
    keep = set(mh.split_targets(population_target_names(cfg), "b", 0))
    p = sample_subject(4, seed=9, cfg=cfg)
    full = sample_subject(4, seed=9, cfg=dict(cfg, targets_half="all"))
    used = [t for t, w in local_weights(p, cfg).items() if w > 0]
    assert used and all(t in keep for t in used)
    # the sliders of the half keep their draw (the same random stream), the others are zero
    sliders = {s["name"]: s for s in local_sliders(tuple(cfg["folders"]), tuple(cfg["exclude"]))}
    for name, v in p["sliders"].items():
        inside = all(t in keep for t in sliders[name]["neg"] + sliders[name]["pos"])
        assert v == (full["sliders"][name] if inside else 0.0)
    mw = macro_weights(p)
    hw = half_macro_weights(mw, cfg)
    assert hw and all(t in keep for t in hw)
    for universal in (True, False):
        part = lambda w: sum(x for t, x in w.items() if t.startswith("macrodetails/universal-") == universal)  # noqa: E731
        assert part(hw) == pytest.approx(part(mw))


def test_free_form_amplitude_sets_the_peak(facefit_home):
    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.synth.population import sample_subject, subject_base_vertices

    head = load_generic_head()
    cfg = dict(load_config()["synth"], free_form_amplitude_mm=[3.0, 8.0])
    peaks = []
    for i in range(3):
        p = sample_subject(i, seed=2, cfg=cfg)
        d = head.from_base(subject_base_vertices(p, cfg)) - head.from_base(subject_base_vertices(dict(p, free_form=[]), cfg))
        peaks.append(np.linalg.norm(d, axis=1).max())
    assert all(2.8 <= x <= 8.2 for x in peaks), peaks  # the generic head's vertices are a subset of the base's
    assert np.ptp(peaks) > 0.3  # drawn per subject
