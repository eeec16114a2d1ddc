"""Each benchmark protocol against its official code: the official scorers were run out of tree on the arrays of
tests/evaluation_fixture.py (160 frames: missing hands, one-hand frames, invalid joints, hands with few valid
joints, five non-square image sizes) and gave the numbers below; handdata's must equal them within 1e-6 relative.

Sources of the numbers (the official code itself never enters the project):
- wildhands: ap229997/hands@83032775 src/utils/eval_modules.py eval_fn_dict["mrrpe.rl", "mpjpe.ra", "mpjpe.pa.ra",
  "pix_err"] (EpicHands: pix_err only, wrapper.py:51-54), each then np.nanmean'd as common/abstract_pl.py:126-137
  does; inputs built as each dataset class builds its targets (letterbox by data_utils.get_transform, GT 2D
  through j2d_processing: int(x') + 1; Ego-Exo4D's unannotated 3D joints zero, ego_exo_dataset.py:81-84); the
  model predicts every hand, so an absent one gets a hand-shaped guess (multiplied by its validity, 0)
- arctic: zc-alexfan/arctic@49f3eb4b src/utils/eval_modules.py eval_mpjpe_ra, common/metrics.py compute_mrrpe
- egoexo4d: EGO4D/ego-exo4d-egopose@2494c0d1 handpose/evaluation/evaluate.py main() on a GT file and prediction
  files written from the arrays (absolute joints, and wrist-relative ones with --offset); it printed
  "MPJPE: 36.18 (mm) P-MPJPE: 16.37 (mm)" and "MPJPE: 25.04 (mm)"
- assemblyhands: facebookresearch/assemblyhands-toolkit@73fe9638 src/dataset/AssemblyHands-Ego/dataset.py
  evaluate(): "MPJPE for single hand sequences: 25.07" over 223 samples
- freihand: lmb-freiburg/freihand@5ea4ab97 eval.py (align_w_scale) and utils/eval_util.py EvalUtil, in cm
- hamer: geopavlakos/hamer@3a01849f hamer/utils/pose_utils.py Evaluator / keypoint_pck_accuracy, subsets
  ALL / VIS / OCC by the fixture's occlusion labels
"""

from __future__ import annotations

import numpy as np
import pytest

from evaluation_fixture import batch, hands
from handdata.evaluation import PROTOCOLS

OFFICIAL = {'wildhands': {'h2o': {'mrrpe/r/l': 48.298423767089844,
                       'mpjpe/ra/h': 25.03408432006836,
                       'mpjpe/pa/ra/r': 13.07505566394276,
                       'mpjpe/pa/ra/l': 12.225284238119276,
                       'mpjpe/pa/ra/h': 12.65017032623291,
                       'pix_err/r': 2.601431369781494,
                       'pix_err/l': 2.690526008605957,
                       'pix_err/h': 2.644493579864502},
               'assemblyhands': {'mrrpe/r/l': 48.298423767089844,
                                 'mpjpe/ra/h': 25.03408432006836,
                                 'mpjpe/pa/ra/r': 13.07505566394276,
                                 'mpjpe/pa/ra/l': 12.225284238119276,
                                 'mpjpe/pa/ra/h': 12.65017032623291,
                                 'pix_err/r': 2.604757785797119,
                                 'pix_err/l': 2.6624553203582764,
                                 'pix_err/h': 2.632171630859375},
               'egoexo4d': {'mrrpe/r/l': 106.89700317382812,
                            'mpjpe/ra/h': 88.05519104003906,
                            'mpjpe/pa/rao/r': 25.090381645807817,
                            'mpjpe/pa/rao/l': 23.988802339239367,
                            'mpjpe/pa/rao/h': 24.527273178100586,
                            'mpjpe/pa/abs/r': 35.51057675072262,
                            'mpjpe/pa/abs/l': 36.898644641041756,
                            'mpjpe/pa/abs/h': 36.42488098144531,
                            'mpjpe/pa/ra/r': 16.584995181504176,
                            'mpjpe/pa/ra/l': 16.111506462384497,
                            'mpjpe/pa/ra/h': 16.425308227539062,
                            'pix_err/r': 2.592241048812866,
                            'pix_err/l': 2.65983510017395,
                            'pix_err/h': 2.6243975162506104},
               'epichands': {'pix_err/r': 2.604757785797119,
                             'pix_err/l': 2.6565399169921875,
                             'pix_err/h': 2.6293303966522217},
               'arctic': {'mrrpe/r/l': 48.298423767089844,
                          'mpjpe/ra/h': 25.03408432006836,
                          'mpjpe/pa/ra/r': 13.07505566394276,
                          'mpjpe/pa/ra/l': 12.225284238119276,
                          'mpjpe/pa/ra/h': 12.65017032623291,
                          'pix_err/r': 2.601431369781494,
                          'pix_err/l': 2.690526008605957,
                          'pix_err/h': 2.644493579864502}},
 'arctic': {'mpjpe/ra/h': 25.03408432006836, 'mrrpe/r/l': 48.298423767089844},
 'egoexo4d': {'mpjpe_mm': 36.181476343579405,
              'pa_mpjpe_mm': 16.365112319192765,
              'mpjpe_offset_mm': 25.037775771949427},
 'assemblyhands': {'mpjpe_single_hand_mm': 25.072669728018575, 'samples': 223},
 'freihand': {'xyz_mean3d_cm': 3.606451854831852,
              'xyz_median3d_cm': 3.4853110031089964,
              'xyz_auc3d': 0.3146925605258939,
              'xyz_al_mean3d_cm': 1.6866893394729978,
              'xyz_al_median3d_cm': 1.6226472831797005,
              'xyz_al_auc3d': 0.6626823793490461},
 'hamer': {'ALL': {'kp3_pck_0.05': 0.7710280373831776,
                   'kp20_pck_0.05': 0.7635467980295566,
                   'kpAvg_pck_0.05': 0.7330008750323292,
                   'kp3_pck_0.1': 0.9719626168224299,
                   'kp20_pck_0.1': 0.9507389162561576,
                   'kpAvg_pck_0.1': 0.9554960411567466,
                   'kp3_pck_0.15': 0.9906542056074766,
                   'kp20_pck_0.15': 0.9901477832512315,
                   'kpAvg_pck_0.15': 0.9931636753264838},
           'VIS': {'kp3_pck_0.05': 0.75,
                   'kp20_pck_0.05': 0.7551020408163265,
                   'kpAvg_pck_0.05': 0.7333435031974229,
                   'kp3_pck_0.1': 0.96875,
                   'kp20_pck_0.1': 0.9387755102040817,
                   'kpAvg_pck_0.1': 0.9531809502715687,
                   'kp3_pck_0.15': 0.9875,
                   'kp20_pck_0.15': 0.9863945578231292,
                   'kpAvg_pck_0.15': 0.9921962580045539},
           'OCC': {'kp3_pck_0.05': 0.8333333333333334,
                   'kp20_pck_0.05': 0.7857142857142857,
                   'kpAvg_pck_0.05': 0.7313848196265675,
                   'kp3_pck_0.1': 0.9814814814814815,
                   'kp20_pck_0.1': 0.9821428571428571,
                   'kpAvg_pck_0.1': 0.9618070520956766,
                   'kp3_pck_0.15': 1.0,
                   'kp20_pck_0.15': 1.0,
                   'kpAvg_pck_0.15': 0.9955898099044136}}}


def _run(name: str, dataset: str, fixture: dict | None = None, **kw) -> dict:
    b = batch(fixture if fixture is not None else hands(0, missing=False), dataset, **kw)
    protocol = PROTOCOLS[name]
    return protocol.reduce(protocol.rows(b), np.ones(len(b), bool))


def _same(got: dict, want: dict, where: str) -> None:
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-6), f"{where} {key}: {got[key]} vs official {value}"


@pytest.mark.parametrize("dataset", list(OFFICIAL["wildhands"]))
def test_wildhands_equals_its_validation_loop(dataset):
    got = _run("wildhands", dataset)["metrics"]
    _same(got, OFFICIAL["wildhands"][dataset], f"wildhands {dataset}")
    assert set(got) == set(OFFICIAL["wildhands"][dataset])  # the keys its loop logs for that set, no more


def test_arctic_equals_its_eval_modules():
    _same(_run("arctic", "arctic")["metrics"], OFFICIAL["arctic"], "arctic")


def test_egoexo4d_equals_the_challenge_script_with_and_without_offset():
    _same(_run("egoexo4d", "egoexo4d")["metrics"], OFFICIAL["egoexo4d"], "egoexo4d")


def test_assemblyhands_equals_the_toolkit():
    result = _run("assemblyhands", "assemblyhands")
    _same(result["metrics"], {"mpjpe_single_hand_mm": OFFICIAL["assemblyhands"]["mpjpe_single_hand_mm"]}, "assemblyhands")
    assert result["counts"]["samples"] == OFFICIAL["assemblyhands"]["samples"]


def test_freihand_equals_its_eval_script():
    _same(_run("freihand", "h2o", hands(0, missing=False, all_valid=True))["metrics"], OFFICIAL["freihand"], "freihand")


def test_hamer_equals_its_evaluator_on_every_subset():
    got = _run("hamer", "h2o", hands(0), with_occlusion=True)["metrics"]
    for subset, values in OFFICIAL["hamer"].items():
        _same(got[subset], values, f"hamer {subset}")


def test_the_protocols_disagree_where_the_issue_says_they_do():
    """The same predictions, several numbers: the reason the record travels with every one of them."""
    fixture = hands(0, missing=False)
    own = _run("handdata", "h2o", fixture)["metrics"]
    wild = _run("wildhands", "h2o", fixture)["metrics"]
    # WildHands counts an absent hand's PA-MPJPE as 0 mm (eval_modules.py:217): lower than the mean over hands
    assert wild["mpjpe/pa/ra/h"] < own["pa_mpjpe_mm"]["all"] - 1
    # its 2D error is in the whole image's 224 letterbox, not the hand crop's: the hand is smaller there
    assert wild["pix_err/h"] < own["l2_crop224_px"]["all"] / 2


def test_every_record_names_its_source_and_choices():
    for name, protocol in PROTOCOLS.items():
        record = protocol.record()
        assert record["name"] == name and record["source"] and record["title"]
        for choice in ("root", "alignment", "joints", "averaging", "2d_normaliser", "quantisation", "missing_hands"):
            assert record["choices"].get(choice), (name, choice)
        if name != "handdata":
            assert "@" in record["source"], name  # repository@commit
    assert any("eval_modules.py:217" in r for r in PROTOCOLS["wildhands"].record()["reproduces"])
