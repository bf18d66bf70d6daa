"""Building blocks of the Numba kernels: lanes and stack scratch (lanes.py), bit-level float codecs
(float_codecs.py), libm-free maths (fast_math.py), tile runs (tiles.py), thread scheduling
(schedule.py), the decorators (jit.py).

Conventions every kernel of the core follows:
- buffers travel as NamedTuples documented once in the module that owns them (TemporalInputs,
  HiZ, ...), so no kernel takes more than a dozen parameters;
- small helpers are `forceinline=True` (LLVM inlines them); never Numba's IR-level inline option,
  which has Numba type the callee again at every call site and made one kernel compile for minutes;
- parallel work is a block kernel, kernel(lo, hi, ...), compiled nogil and run on parallel_for's
  threads (schedule.py), not a prange loop: Numba compiles a prange body a second time as a gufunc
  and optimises everything it calls again (a third of a cold compile). The exceptions are
  passes/intersect.py's _validate_kernel, whose prange form runs 1.3x faster, and the `@streaming`
  kernels (jit.py): short memory-bound loops a frame calls several times, where Numba's pool
  starts a call in microseconds and parallel_for's hand-off costs tens per thread (their parfor
  compile is about a second, once). A prange body never stores through a NamedTuple field
  (`out.a[i] = v`), which Numba 0.68's parfor lowering loses;
- `cache=True` everywhere, error_model="numpy" (no Python exceptions from arithmetic), fast-math
  limited to FMA contraction (fast_math.FMA_ONLY).
"""
