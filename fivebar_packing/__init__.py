"""fivebar_packing: the packing cell of a hybrid-drive five-bar linkage."""

import os

__version__ = '0.1.0'

# numpy picks its kernels by CPU when it is imported, and its AVX-512 ones round sin, cos, exp and
# their kin differently from the AVX2 ones; an NSGA-II run follows the last bit, so the same seed
# gave another mechanism on an AVX-512 host. Pinned to AVX2 (no slower here), that host gives the
# figures of docs/synthesis.md again, which AVX2 hosts made. This takes effect only where
# numpy is not imported yet (scripts/env.sh exports it for the tests); a value of the user's
# own, even an empty one, stands. numpy 2's names (constraints.txt pins it).
os.environ.setdefault('NPY_DISABLE_CPU_FEATURES', 'X86_V4 AVX512_ICL AVX512_SPR')
