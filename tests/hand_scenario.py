"""The hand-made scenario of the metric tests (metrics.md).

The main hand-made scenario (N = 20, dt = 0.5 s, warm-up W = 2, grace G = 2):

    k       0 1 2 3 | 4 5 6 7 | 8 9 | 10 11 12 | 13 14 15 | 16 17 | 18 19
    label   0 0 0 0 | 1 1 1 1 | 0 0 |  0  0  0 |  5  5  5 |  6  6 |  0  0
    alarm   . x . . | . x x x | . x |  .  x  . |  .  .  . |  x  . |  .  x
    decide  . 3 . . | . 2 1 1 | . 1 |  .  4  . |  .  .  . |  6  . |  .  0

- k < 2 is warm-up: the alarm (and decision 3) at k = 1 are ignored.
- Grace: 8, 9 after event A = [4, 8); 18, 19 after event C = [16, 18). Event B = [13, 16)
  is followed directly by C, so it has no fault-free grace samples.
- Detection windows: A [4, 10); B [13, 16) (clipped at C's onset, 16); C [16, 20).
"""

import numpy as np

N, DT, W, G = 20, 0.5, 2, 2
LABELS = np.array([0, 0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 0, 0, 5, 5, 5, 6, 6, 0, 0], np.int32)
ALARM = np.zeros(N, bool)
ALARM[[1, 5, 6, 7, 9, 11, 16, 19]] = True
DECISION = np.zeros(N, np.int32)
DECISION[[1, 5, 6, 7, 9, 11, 16, 19]] = [3, 2, 1, 1, 1, 4, 6, 0]
NAN = np.nan
