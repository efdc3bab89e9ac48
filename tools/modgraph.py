#!/usr/bin/env python3
"""Prints each crate's module graph as layers: the modules of a folder, ordered so that every
`crate::`/`super::` import between siblings points to an earlier line (downward). A cycle has
no such order and is printed as one. Text-level, like the project's cycle check.

Usage: python3 tools/modgraph.py [CRATE ...]   (default: every crate under crates/)
"""
import os
import re
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
PATH = re.compile(r"\b(crate|super)((?:::[A-Za-z_]\w*)+)")
GROUP = re.compile(r"\buse\s+(crate|super)::\{([^;]*)\};", re.S)


def modules(src):
    """Module path (tuple) -> file, for every .rs under src."""
    out = {}
    for root, _, files in os.walk(src):
        for f in files:
            if f.endswith(".rs"):
                parts = os.path.relpath(os.path.join(root, f), src)[:-3].split(os.sep)
                if parts[-1] in ("mod", "lib", "main"):
                    parts = parts[:-1]
                out[tuple(parts)] = os.path.join(root, f)
    return out


def code(path):
    text = open(path, encoding="utf-8").read()
    text = re.sub(r"//[^\n]*", "", text)
    return re.sub(r'"(?:\\.|[^"\\])*"', '""', text)


def references(mod, text, mods):
    """The deepest known module each import names, seen from `mod`."""
    refs = [(h, p.split("::")[1:]) for h, p in PATH.findall(text)]
    for h, items in GROUP.findall(text):
        refs += [(h, i.strip().split("::")) for i in items.split(",") if i.strip()]
    for head, segs in refs:
        base = [] if head == "crate" else list(mod[:-1])
        best = None
        for s in segs:
            base = base[:-1] if s == "super" else base + [s.strip("{} ")]
            if tuple(base) in mods:
                best = tuple(base)
        if best is not None:
            yield best


def sibling_edges(mods):
    """(folder, from-child, to-child) for each import between children of one folder."""
    edges = set()
    for m, f in mods.items():
        for t in references(m, code(f), mods):
            i = 0
            while i < min(len(m), len(t)) and m[i] == t[i]:
                i += 1
            if i < len(m) and i < len(t):
                edges.add((m[:i], m[i], t[i]))
    return edges


def layers(children, deps):
    """Children ordered so each depends only on earlier ones; what is left is a cycle."""
    order, left = [], set(children)
    while left:
        ready = sorted(c for c in left if not (deps.get(c, set()) & left))
        if not ready:
            return order, sorted(left)
        order.append(ready)
        left -= set(ready)
    return order, []


def main():
    crates = sys.argv[1:] or sorted(os.listdir(os.path.join(ROOT, "crates")))
    for c in crates:
        src = os.path.join(ROOT, "crates", c, "src")
        if not os.path.isdir(src):
            continue
        mods = modules(src)
        edges = sibling_edges(mods)
        print(f"# {c}")
        folders = sorted({m[:-1] for m in mods if m})
        for folder in folders:
            children = sorted({m[len(folder)] for m in mods if len(m) > len(folder) and m[: len(folder)] == folder})
            deps = {}
            for f, a, b in edges:
                if f == folder:
                    deps.setdefault(a, set()).add(b)
            order, cycle = layers(children, deps)
            name = "::".join(folder) or "crate"
            print(f"{name}:")
            for level in order:
                print("  " + ", ".join(f"{x} -> {{{', '.join(sorted(deps[x]))}}}" if x in deps else x for x in level))
            if cycle:
                print("  CYCLE: " + ", ".join(cycle))
        print()


if __name__ == "__main__":
    main()
