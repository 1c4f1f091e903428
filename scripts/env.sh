# Sourced by scripts/run and scripts/test: keep every DDS participant on loopback.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
export MPLBACKEND=Agg
# numpy's AVX-512 kernels round differently, and a synthesis follows the last bit: the same
# kernels on every host (fivebar_packing/__init__.py sets this too, where numpy comes later).
export NPY_DISABLE_CPU_FEATURES="${NPY_DISABLE_CPU_FEATURES-X86_V4 AVX512_ICL AVX512_SPR}"
