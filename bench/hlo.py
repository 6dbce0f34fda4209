"""Kernel counts of compiled XLA programs (the HLO text of `jit(f).lower(...).compile()`),
shared by the extraction benches and the speed-switch tests."""
from __future__ import annotations

import re

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+) = .*? ([a-z][a-z0-9\-]*)\((.*)$")
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all",
         "add-dependency", "opt-barrier", "partition-id", "replica-id", "domain"}


def _computations(hlo: str) -> tuple[dict, str]:
    """{name: [instruction lines]} of an HLO module's text, and the entry's name."""
    comps, entry, name = {}, None, None
    for line in hlo.splitlines():
        head = re.match(r"^(ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$", line)
        if head and not line.startswith(" "):
            name = head.group(2)
            comps[name] = []
            entry = name if head.group(1) else entry
        elif line.startswith("}"):
            name = None
        elif name is not None and " = " in line:
            comps[name].append(line)
    return comps, entry


def kernel_counts(hlo: str) -> dict:
    """Kernel counts of an optimized HLO module (`jit(f).lower(...).compile().as_text()`).

    The computations that run as a sequence of kernels are the entry and what while /
    conditional / call ops run; in them every op is one kernel except tuple plumbing
    (parameter, constant, get-tuple-element, tuple, bitcast, ...) and the control ops
    themselves. `kernels_per_step`: the kernels one iteration of the main loop (the entry's
    while with the largest known trip count, i.e. the train chunk's scan) launches,
    counting a nested while as trip count x (body + condition) and a conditional as its
    largest branch. The static counts (`fusions`, `custom_calls`, `matmuls`, `while_loops`,
    `conditionals`, `kernels`) are over all those computations, each counted once;
    `matmuls` are the kernels that multiply matrices: a dot, a fusion holding one (XLA:GPU's
    Triton gemms, XLA:CPU's library fusions) or a cuBLAS gemm custom call."""
    comps, entry = _computations(hlo)
    parsed = {}
    for name, lines in comps.items():
        ops = []
        for line in lines:
            m = _INSTR.match(line)
            if m:
                ops.append((m.group(2), m.group(3)))
        parsed[name] = ops

    def refs(rest: str, *keys) -> list:
        out = []
        for key in keys:
            m = re.search(key + r"=\{?([^}=]*?)\}?(?:,\s*[a-z_]+=|$)", rest)
            if m:
                out += [r.strip().lstrip("%") for r in m.group(1).split(",") if r.strip()]
        return out

    def trips(rest: str) -> int:
        m = re.search(r'"known_trip_count":\{"n":"(\d+)"\}', rest)
        return int(m.group(1)) if m else 1

    static = dict(fusions=0, custom_calls=0, matmuls=0, while_loops=0, conditionals=0,
                  kernels=0)
    seen = set()

    def has_dot(name: str) -> bool:
        return any(op in ("dot", "convolution") or (op == "fusion" and any(
            has_dot(c) for c in refs(rest, "calls"))) for op, rest in parsed.get(name, []))

    def is_matmul(op: str, rest: str) -> bool:
        if op in ("dot", "convolution"):
            return True
        if op == "custom-call":
            target = re.search(r'custom_call_target="([^"]*)"', rest)
            return bool(target) and any(k in target.group(1).lower() for k in ("gemm", "matmul"))
        return op == "fusion" and any(has_dot(c) for c in refs(rest, "calls"))

    def visit(name: str, tally: bool = True) -> int:
        """Kernels one run of computation `name` launches; with `tally`, adds its ops to
        `static` the first time it is seen."""
        first = tally and name not in seen
        seen.add(name)
        launched = 0
        for op, rest in parsed.get(name, []):
            if op == "while":
                body, cond = refs(rest, "body")[0], refs(rest, "condition")[0]
                launched += trips(rest) * (visit(body, tally) + visit(cond, tally))
                static["while_loops"] += first
            elif op == "conditional":
                branches = refs(rest, "branch_computations") or refs(
                    rest, "true_computation", "false_computation")
                launched += max((visit(b, tally) for b in branches), default=0)
                static["conditionals"] += first
            elif op == "call":
                launched += sum(visit(c, tally) for c in refs(rest, "to_apply"))
            elif op not in _FREE:
                launched += 1
                if first:
                    static["kernels"] += 1
                    static["fusions"] += op == "fusion"
                    static["custom_calls"] += op == "custom-call"
                    static["matmuls"] += is_matmul(op, rest)
        return launched

    total = visit(entry)
    main = [(trips(rest), refs(rest, "body")[0], refs(rest, "condition")[0])
            for op, rest in parsed.get(entry, []) if op == "while"]
    per_step = 0
    if main:
        _, body, cond = max(main)
        per_step = visit(body, False) + visit(cond, False)
    return {"kernels_per_step": per_step, "kernels_per_call": total, **static}


# ---------------------------------------------------------------- the timed loops
