"""What the eigensolve will cost, from the number of grid nodes in Ω.

The eigensolve's matrices have one row per node of Ω = {φ ≥ 1} and ~150–180 non-zeros a row; its
factor, workspace and eigenvectors grow about linearly with the nodes, and so does its time
(docs/benchmarks.md).  The linear model below was measured with ``benchmarks/bench_load.py
--calibrate`` (docs/hardening.md); the service's up-front estimate (``service.limits``) and its
settings ``VOLSEG_ESTIMATE_BASE_MB`` / ``VOLSEG_ESTIMATE_MB_PER_NODE`` use it with these defaults,
and ``volseg segment`` / ``volseg eigen`` check it against the memory the machine has free before
they start the eigensolve.
"""

from __future__ import annotations

#: Peak MB of an eigensolve besides its nodes (the interpreter, the libraries, the grid).
MEMORY_BASE_MB = 250.0
#: Peak MB per node in Ω (matrices, factor, eigenvectors), for k ≪ 200 eigenpairs: above the
#: calibration's 0.022 (2026-12-24, fresh processes, 1 k – 57 k nodes), because a worker that has
#: run other stages holds more (the horse's 87 k nodes: 2.2 GB in a fresh process, 3.3 GB in a
#: service's worker) and the factor's fill-in grows faster than the nodes.
MEMORY_MB_PER_NODE = 0.035
#: Eigensolve seconds per node in Ω (assembly, factor, iterations): twice the calibration's mean.
SECONDS_PER_NODE = 0.0005


def eigensolve_memory_mb(omega_nodes: int, k: int, base_mb: float = MEMORY_BASE_MB,
                         mb_per_node: float = MEMORY_MB_PER_NODE) -> float:
    """Estimated peak memory (MB) of the eigensolve of ``k`` eigenpairs on ``omega_nodes`` nodes of Ω.

    ``base_mb + mb_per_node × omega_nodes × (1 + k / 200)``: the eigenvectors add k values a node.
    """
    return base_mb + mb_per_node * omega_nodes * (1.0 + k / 200.0)
