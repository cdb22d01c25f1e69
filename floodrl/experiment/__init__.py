"""Training, evaluation, figures and tracking of the paper's experiment (sections 3.5–5)."""

import os

# Torch's OpenMP workers spin while they wait for work by default. Training alternates between
# the Numba simulator and the network in one process, and CPU machines are often shared: spinning
# workers then steal the cores they wait for (measured here: 4x slower steps on a busy 2-core
# machine, against 20 % faster than one thread with passive waiting). Must be set before torch
# loads its OpenMP runtime; a user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
