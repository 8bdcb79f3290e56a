"""dnpg's numerics compiled with numba: every float that reaches a digest, computed in a fixed order.

What makes the bits the same on every x86-64 CPU (docs/numerics.md has the whole argument):

* loops in an order the code spells out -- a reduction has a fixed number of partial sums combined in a fixed
  order, never a library reduction whose blocking depends on the vector width (BLAS, MKL, torch's kernels);
* no fast-math: LLVM may not reassociate, contract a*b + c into an FMA, or use approximate reciprocals, whatever
  instructions the CPU has (numba's default; ``jit.kernel`` never sets ``fastmath``);
* no libm in the digests: exp, log and pow are :mod:`dnpg.kernels.mathlib`'s own, because glibc picks an FMA
  variant of exp / log / pow at load time on CPUs that have FMA;
* only IEEE-754 operations that are correctly rounded (+, -, *, /, sqrt), so vectorised and scalar code agree.

Modules: ``lanes`` (the fixed-order sums as explicit 4-lane vectors), ``mathlib`` (exp, log, pow), ``critic`` (the
distributed critic step, eqs. 28a-28c, the range check of a received W_j(t), W_i,out of eq. 29), ``actor`` (the
softmax policy, eqs. 19-20 and 25, the actor's gradient estimate and step, eqs. 30-31, and its entropy term),
``exact`` (the exact evaluator's J and grad J), ``warm`` (compile or load every kernel before a process forks its
roles).
"""
