import numpy as np

from piezo_ident.models.play import play_bank


def test_play_operator_hand_computed():
    # radius 1, start at 0: up to 3 (state follows u - 1), back to 1.5 (state held at 2), down to -1 (state u + 1)
    u = np.array([0.5, 3.0, 1.5, -1.0, 0.0])
    p = play_bank(u, [1.0])
    assert np.array_equal(p[:, 0], [0.0, 2.0, 2.0, 0.0, 0.0])
