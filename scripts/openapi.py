#!/usr/bin/env python
"""The service's OpenAPI document, committed as ``docs/openapi.json``, and its breaking-change check.

    python scripts/openapi.py write              # regenerate docs/openapi.json
    python scripts/openapi.py check              # fails: stale file, invalid document, breaking change
    python scripts/openapi.py check --base origin/main
    python scripts/openapi.py diff OLD.json NEW.json   # the breaking changes between two files

The document is the one the app serves before a demo site is ready (``create_app().openapi()``,
no lifespan): the running service only swaps in the demo site's request and answer examples.

``check`` fails when the committed file differs from what the code serves, when the document is
not valid OpenAPI (openapi-spec-validator, if installed), or when it removes or narrows something
a client relies on compared with the base version: a removed path, operation, request media type
or response field (required before), a new required request field or parameter, a request
property a closed schema no longer takes, an enum value removed, a required response field that
may now be null. The base is ``--base REV`` (or ``LAMP_OPENAPI_BASE``); by default the newest
committed ``docs/openapi.json`` that differs from the working one (so the check still sees the
last commit's change). A breaking change passes only with a breaking version bump of
``info.version`` (the major number; the minor one while the major is 0).
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any, Iterator

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "openapi.json"
REL = DOC.relative_to(ROOT).as_posix()
METHODS = ("get", "put", "post", "delete", "patch", "head", "options", "trace")


# ---------------------------------------------------------------------- the document
def served_document() -> dict[str, Any]:
    """What ``GET /openapi.json`` gives before a demo site is ready."""
    sys.path.insert(0, str(ROOT))
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from app.main import create_app

    return create_app().openapi()


def dumps(doc: dict[str, Any]) -> str:
    return json.dumps(doc, indent=2, ensure_ascii=False) + "\n"


def validation_problem(doc: dict[str, Any]) -> str | None:
    """Why ``doc`` is not valid OpenAPI (None: valid, or no validator installed)."""
    try:
        from openapi_spec_validator import validate
    except ImportError:
        print("openapi.py: openapi-spec-validator is not installed: document not validated", file=sys.stderr)
        return None
    try:
        validate(doc)
    except Exception as e:  # noqa: BLE001 - the validator's errors have several types
        return str(e).splitlines()[0]
    return None


# ---------------------------------------------------------------------- breaking changes
class _Walk:
    """Compare two schemas position by position (``$ref`` resolved in each document)."""

    def __init__(self, old: dict[str, Any], new: dict[str, Any]) -> None:
        self.docs = (old, new)
        self.found: list[str] = []
        self.seen: set[tuple[str, str, str]] = set()

    def resolve(self, schema: Any, side: int) -> tuple[dict[str, Any], str]:
        ref = ""
        while isinstance(schema, dict) and "$ref" in schema:
            ref = schema["$ref"]
            node: Any = self.docs[side]
            for part in ref.lstrip("#/").split("/"):
                node = node.get(part, {}) if isinstance(node, dict) else {}
            schema = node
        return (schema if isinstance(schema, dict) else {}), ref

    def branches(self, schema: dict[str, Any], side: int) -> list[tuple[str, dict[str, Any], str]]:
        """``(key, schema, ref)`` of a union's non-null members, or of the schema itself."""
        members = schema.get("anyOf") or schema.get("oneOf") or [schema]
        out = []
        for i, m in enumerate(members):
            s, ref = self.resolve(m, side)
            if s.get("type") == "null":
                continue
            key = ref.rsplit("/", 1)[-1] if ref else str(s.get("type", i if len(members) > 1 else "-"))
            out.append((key, s, ref))
        return out

    @staticmethod
    def nullable(schema: dict[str, Any]) -> bool:
        members = schema.get("anyOf") or schema.get("oneOf") or []
        return schema.get("type") == "null" or (isinstance(schema.get("type"), list) and "null" in schema["type"]) \
            or any(isinstance(m, dict) and m.get("type") == "null" for m in members)

    def compare(self, old: Any, new: Any, where: str, request: bool) -> None:
        old, old_ref = self.resolve(old, 0)
        new, new_ref = self.resolve(new, 1)
        key = (old_ref or where, new_ref or where, "req" if request else "resp")
        if (old_ref or new_ref) and key in self.seen:
            return
        self.seen.add(key)
        if "const" in old and "const" in new and old["const"] != new["const"]:
            self.found.append(f"{where}: constant {old['const']!r} is now {new['const']!r}")
        old_enum, new_enum = old.get("enum"), new.get("enum")
        if old_enum is not None and new_enum is not None:
            for v in old_enum:
                if v not in new_enum:
                    self.found.append(f"{where}: enum value {v!r} removed")
        olds, news = self.branches(old, 0), self.branches(new, 1)
        if len(olds) > 1 or len(news) > 1:
            by_key = dict((k, (s, r)) for k, s, r in news)
            for k, s, _ in olds:
                if k in by_key:
                    self.compare(s, by_key[k][0], f"{where}|{k}", request)
                elif request:
                    self.found.append(f"{where}: the {k} form of this value is no longer accepted")
            return
        if not olds or not news:
            return
        old, new = olds[0][1], news[0][1]
        self._object(old, new, where, request)
        if "items" in old and "items" in new:
            self.compare(old["items"], new["items"], f"{where}[]", request)
        if isinstance(old.get("additionalProperties"), dict) and isinstance(new.get("additionalProperties"), dict):
            self.compare(old["additionalProperties"], new["additionalProperties"], f"{where}{{}}", request)

    def _object(self, old: dict[str, Any], new: dict[str, Any], where: str, request: bool) -> None:
        oprops, nprops = old.get("properties", {}), new.get("properties", {})
        oreq, nreq = set(old.get("required", [])), set(new.get("required", []))
        if request:
            for name in sorted(nreq - oreq):
                self.found.append(f"{where}.{name}: new required request field")
            if new.get("additionalProperties") is False:
                for name in sorted(set(oprops) - set(nprops)):
                    self.found.append(f"{where}.{name}: request field no longer accepted")
        else:
            for name in sorted(oreq):
                if name not in nprops:
                    self.found.append(f"{where}.{name}: required response field removed")
                elif name not in nreq:
                    self.found.append(f"{where}.{name}: response field no longer required")
                elif not self.nullable(self.resolve(oprops.get(name, {}), 0)[0]) and \
                        self.nullable(self.resolve(nprops[name], 1)[0]):
                    self.found.append(f"{where}.{name}: required response field may now be null")
        for name in sorted(set(oprops) & set(nprops)):
            self.compare(oprops[name], nprops[name], f"{where}.{name}", request)


def _operations(doc: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, item in doc.get("paths", {}).items():
        for method in METHODS:
            if method in item:
                yield path, method, item[method]


def _parameters(op: dict[str, Any], doc: dict[str, Any]) -> dict[tuple[str, str], dict[str, Any]]:
    walk = _Walk(doc, doc)
    params = (walk.resolve(p, 0)[0] for p in op.get("parameters", []))
    return {(p.get("in", ""), p.get("name", "")): p for p in params}


def breaking_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """What a client built against ``old`` relies on that ``new`` removes or narrows."""
    walk = _Walk(old, new)
    new_ops = {(p, m): op for p, m, op in _operations(new)}
    gone = [path for path in old.get("paths", {}) if path not in new.get("paths", {})]
    walk.found.extend(f"{path}: path removed" for path in gone)
    for path, method, op in _operations(old):
        where = f"{method.upper()} {path}"
        if path in gone:
            continue
        walk.seen.clear()  # each operation lists what it breaks
        nop = new_ops.get((path, method))
        if nop is None:
            walk.found.append(f"{where}: operation removed")
            continue
        oparams, nparams = _parameters(op, old), _parameters(nop, new)
        for key, p in nparams.items():
            if p.get("required") and not (oparams.get(key) or {}).get("required"):
                walk.found.append(f"{where}: new required {key[0]} parameter {key[1]!r}")
        for key, p in oparams.items():
            if key in nparams:
                walk.compare(p.get("schema", {}), nparams[key].get("schema", {}), f"{where} {key[1]}", True)
        obody = walk.resolve(op.get("requestBody", {}), 0)[0].get("content", {})
        nbody = walk.resolve(nop.get("requestBody", {}), 1)[0].get("content", {})
        if nop.get("requestBody", {}).get("required") and not op.get("requestBody", {}).get("required"):
            walk.found.append(f"{where}: request body now required")
        for ctype, media in obody.items():
            if ctype not in nbody:
                walk.found.append(f"{where}: request media type {ctype} removed")
            else:
                walk.compare(media.get("schema", {}), nbody[ctype].get("schema", {}), f"{where} body", True)
        nresp = nop.get("responses", {})
        for status, resp in op.get("responses", {}).items():
            if not str(status).startswith("2"):
                continue
            if status not in nresp:
                walk.found.append(f"{where}: response {status} removed")
                continue
            ocontent = walk.resolve(resp, 0)[0].get("content", {})
            ncontent = walk.resolve(nresp[status], 1)[0].get("content", {})
            for ctype, media in ocontent.items():
                if ctype not in ncontent:
                    walk.found.append(f"{where}: {status} response media type {ctype} removed")
                else:
                    walk.compare(media.get("schema", {}), ncontent[ctype].get("schema", {}),
                                 f"{where} {status}", False)
    return walk.found


def breaking_bump(old_version: str, new_version: str) -> bool:
    """Whether ``new_version`` announces breaking changes against ``old_version`` (semver: the
    major number; the minor one while the major is 0)."""
    def parts(v: str) -> tuple[int, int]:
        nums = [int("".join(ch for ch in x if ch.isdigit()) or 0) for x in v.split(".")[:2]]
        return (nums + [0, 0])[0], (nums + [0, 0])[1]

    (omaj, omin), (nmaj, nmin) = parts(old_version), parts(new_version)
    return nmaj > omaj or (nmaj == omaj == 0 and nmin > omin)


# ---------------------------------------------------------------------- git
def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout


def base_document(base: str | None, current: str) -> tuple[str, dict[str, Any]] | None:
    """``(revision, document)`` to compare with, or None when no earlier version exists."""
    if base:
        return base, json.loads(_git("show", f"{base}:{REL}"))
    for rev in _git("log", "--format=%H", "--", REL).split():
        try:
            text = _git("show", f"{rev}:{REL}")
        except subprocess.CalledProcessError:
            continue  # the commit deleted it
        if text != current:
            return rev[:12], json.loads(text)
    return None


# ---------------------------------------------------------------------- commands
def check(base: str | None) -> int:
    doc = served_document()
    text = dumps(doc)
    committed = DOC.read_text() if DOC.exists() else ""
    failed = False
    if not committed:
        print(f"openapi.py: {REL} is missing: run `python scripts/openapi.py write` and commit it", file=sys.stderr)
        failed = True
    elif committed != text:
        diff = list(difflib.unified_diff(committed.splitlines(), text.splitlines(), f"{REL} (committed)",
                                         f"{REL} (served)", lineterm="", n=1))
        print("\n".join(diff[:60] + ([f"... {len(diff) - 60} more diff lines"] if len(diff) > 60 else [])))
        print(f"openapi.py: {REL} differs from the served document: run `python scripts/openapi.py write` "
              f"and commit it", file=sys.stderr)
        failed = True
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    if doc.get("info", {}).get("version") != declared:
        print(f"openapi.py: the served info.version {doc.get('info', {}).get('version')!r} is not pyproject's "
              f"{declared!r}: reinstall the package (pip install -e .), then write", file=sys.stderr)
        failed = True
    problem = validation_problem(doc)
    if problem:
        print(f"openapi.py: the served document is not valid OpenAPI: {problem}", file=sys.stderr)
        failed = True
    found = base_document(base or os.environ.get("LAMP_OPENAPI_BASE") or None, text)
    if found is None:
        print(f"openapi.py: no earlier committed {REL}: nothing to compare with")
    else:
        rev, old = found
        changes = breaking_changes(old, doc)
        ov, nv = old.get("info", {}).get("version", "0"), doc.get("info", {}).get("version", "0")
        for c in changes:
            print(f"  breaking: {c}")
        if changes and breaking_bump(ov, nv):
            print(f"openapi.py: {len(changes)} breaking change(s) against {rev}, announced by version {ov} -> {nv}")
        elif changes:
            print(f"openapi.py: {len(changes)} breaking change(s) against {REL} of {rev} (version {ov} -> {nv}): "
                  f"keep what clients rely on, or bump the version's major (0.x: minor) number", file=sys.stderr)
            failed = True
        else:
            print(f"openapi.py: no breaking change against {rev}")
    if not failed:
        print(f"openapi.py: {REL} is current")
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("write", help=f"regenerate {REL}")
    c = sub.add_parser("check", help="fail on a stale file, an invalid document or a breaking change")
    c.add_argument("--base", help=f"git revision whose {REL} clients were built against")
    d = sub.add_parser("diff", help="list the breaking changes from OLD to NEW")
    d.add_argument("old", type=Path)
    d.add_argument("new", type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "write":
        DOC.write_text(dumps(served_document()))
        print(f"openapi.py: wrote {REL}")
        return 0
    if args.cmd == "diff":
        changes = breaking_changes(json.loads(args.old.read_text()), json.loads(args.new.read_text()))
        print("\n".join(changes) if changes else "no breaking change")
        return 1 if changes else 0
    return check(args.base)


if __name__ == "__main__":
    sys.exit(main())
