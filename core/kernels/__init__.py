"""Building blocks of the Numba kernels: lanes and stack scratch (lanes.py), bit-level float codecs
(float_codecs.py), libm-free maths (fast_math.py), tile runs (tiles.py), thread scheduling
(schedule.py).

Conventions every kernel of the core follows:
- buffers travel as NamedTuples documented once in the module that owns them (TemporalInputs,
  HiZ, ...), so no kernel takes more than a dozen parameters;
- small helpers are `forceinline=True` (LLVM inlines them); never Numba's IR-level inline option,
  which has Numba type the callee again at every call site and made one kernel compile for minutes;
- a `prange` body never writes through a NamedTuple field (`out.a[i] = v`): Numba 0.68's parfor
  lowering loses such stores (tests/test_code_shape.py checks none is left). Unpack the array into
  a local before the loop, or write in a function the body calls;
- `cache=True` everywhere, error_model="numpy" (no Python exceptions from arithmetic), fast-math
  limited to FMA contraction (fast_math.FMA_ONLY).
"""
