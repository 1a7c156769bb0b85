"""experiments.bc_diagnosis: the agreement counts against a hand-worked case (the command
itself runs on the smoke run directory in tests/test_main_job.py)."""

import numpy as np
import pytest

from experiments import bc_diagnosis


def test_action_agreement_hand_case():
    # Two episodes, T = 4 (rows t, columns b). Labels: b0 = 1 1 2 0, b1 = 4 4 1 (dead).
    label = np.array([[1, 4], [1, 4], [2, 1], [0, 0]])
    pred = np.array([[1, 1], [1, 4], [1, 1], [0, 3]])
    mask = np.array([[1, 1], [1, 1], [1, 1], [1, 0]], bool)
    r = bc_diagnosis.action_agreement(pred, label, mask, num_actions=5, vertical=(4,))
    # live steps 7; right: b0 t0 t1 t3, b1 t1 t2 -> 5 / 7
    assert r["live_steps"] == 7 and r["accuracy"] == pytest.approx(5 / 7)
    # changes (live): b0 t0 (first), t2 (1->2), t3 (2->0); b1 t0 (first), t2 (4->1) = 5,
    # right among them: b0 t0, b0 t3, b1 t2 -> 3 / 5; elsewhere b0 t1 ok, b1 t1 ok -> 2 / 2
    assert r["changes"] == 5
    assert r["accuracy_at_changes"] == pytest.approx(3 / 5)
    assert r["accuracy_elsewhere"] == pytest.approx(1.0)
    # first wrong live step: b0 t2 (label 2, pred 1), b1 t0 (label 4, pred 1)
    assert r["first_disagreement"] == [2, 0]
    conf = np.array(r["confusion"])
    assert conf.sum() == 7 and conf[4, 1] == 1 and conf[4, 4] == 1 and conf[2, 1] == 1
    assert conf[1, 1] == 3 and conf[0, 0] == 1  # b0 t0, t1 and b1 t2; b0 t3
    # vertical labels (4): b1 t0, t1 -> 2 / 7
    assert r["vertical_label_share"] == pytest.approx(2 / 7)


def test_action_agreement_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"\[T, B\]"):
        bc_diagnosis.action_agreement(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((2, 3)), 4)

