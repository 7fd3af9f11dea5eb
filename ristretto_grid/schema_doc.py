"""The documentation of every key of the run schema, read from ``config.py`` itself.

A key's text is the comment on its line in the schema dataclass, else the comment block right
above it, else the sentence of the class docstring that names it (````key````); a subclass
that redefines a field without a comment (``BWFSConfig.type``) takes its parent's. Defaults
are those of a plain run (``compose([])``: the schema filled by the default group options of
``conf/config.yaml``); the unit comes from a ``[unit]`` in the text or from the name's suffix.
The configuration reference of the documentation is generated from this, and a test fails
when a key has no text (:func:`undocumented`).
"""
from __future__ import annotations

import dataclasses
import functools
import inspect
import io
import re
import textwrap
import tokenize
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from . import config as C

#: name suffix -> unit (SI unless the name says otherwise)
SUFFIX_UNITS = (("_photons_per_ms", "photons/ms"), ("_arcsec", "arcsec"), ("_mps", "m/s"), ("_deg", "deg"), ("_hpa", "hPa"), ("_ppm", "ppm"),
                ("_hz", "Hz"), ("_lod", "lambda/D"), ("_rad_1600", "rad at 1600 nm"), ("_rad", "rad"),
                ("_nm", "nm"), ("_m", "m"), ("_s", "s"), ("_e", "e-"), ("_c", "degC"), ("_ms", "ms"))
_UNIT_IN_TEXT = re.compile(r"\[([^\]]{1,40})\]")


@dataclass(frozen=True)
class KeyDoc:
    key: str            # dotted key, e.g. xao.rwfs.sides
    type: str           # the annotation, e.g. float, Optional[List[float]]
    default: Any        # value in a plain run (compose([])); "(required)" when nothing fills it
    unit: str
    text: str           # what it means ("" when undocumented)
    section: str        # the dotted section, e.g. xao.rwfs


def _field_comments(cls: type) -> Dict[str, str]:
    """field name -> comment text of the dataclass ``cls``'s own body (not inherited)."""
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = src.splitlines()
    comments: Dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    body_indent = None
    out: Dict[str, str] = {}
    for no, line in enumerate(lines, start=1):
        m = re.match(r"^(\s+)([A-Za-z_]\w*)\s*:\s*[^=]+(=|$)", line)
        if not m or line.strip().startswith("#"):
            continue
        if body_indent is None:
            body_indent = m.group(1)
        if m.group(1) != body_indent:
            continue
        name = m.group(2)
        parts: List[str] = []
        k = no - 1                          # the comment block right above (no blank line between)
        block: List[str] = []
        while k >= 1 and lines[k - 1].strip().startswith("#"):
            block.insert(0, comments.get(k, ""))
            k -= 1
        block = [b for b in block if not b.startswith("---")]
        if block:
            parts.append(" ".join(block))
        if no in comments and not line.strip().startswith("#"):
            parts.append(comments[no])
        if parts:
            out[name] = " ".join(p for p in parts if p)
    return out


def _own_doc(cls: type) -> str:
    """The class docstring, "" for the signature that dataclass writes when there is none."""
    doc = cls.__dict__.get("__doc__") or ""
    return "" if doc.startswith(cls.__name__ + "(") else inspect.cleandoc(doc)


def _docstring_text(cls: type, name: str) -> str:
    doc = _own_doc(cls)
    if f"``{name}``" not in doc:
        return ""
    flat = " ".join(doc.split())
    for sentence in re.split(r"(?<=[.;])\s+", flat):
        if f"``{name}``" in sentence:
            return sentence.replace("``", "`")
    return ""


def _text(cls: type, name: str) -> str:
    for c in cls.__mro__:
        if not dataclasses.is_dataclass(c) or name not in getattr(c, "__annotations__", {}):
            continue
        t = _field_comments(c).get(name) or _docstring_text(c, name)
        if t:
            return t
    return ""


def _unit(name: str, text: str) -> str:
    m = _UNIT_IN_TEXT.search(text)
    if m:
        return m.group(1)
    for suffix, unit in SUFFIX_UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def _type_name(t: Any) -> str:
    s = t.__name__ if isinstance(t, type) else str(t)
    return s.replace("typing.", "").replace("NoneType", "None")


def _sub_dataclass(t: Any) -> Optional[type]:
    args = [a for a in typing.get_args(t) if a is not type(None)] if typing.get_origin(t) is typing.Union else [t]
    return next((a for a in args if dataclasses.is_dataclass(a)), None)


def _walk(cls: type, prefix: str, defaults: Any, out: List[KeyDoc], sections: List[Tuple[str, str]]) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        key = prefix + f.name
        value = defaults.get(f.name, "(required)") if isinstance(defaults, dict) else defaults
        sub = _sub_dataclass(t)
        if sub is not None:
            own = " ".join(_own_doc(sub).split("\n\n")[0].split())
            sections.append((key, " ".join(x for x in (_text(cls, f.name), own) if x)))
            _walk(sub, key + ".", value if isinstance(value, dict) else "(unset: the section is null)",
                  out, sections)
            continue
        text = _text(cls, f.name)
        if value == "???":
            value = "(required)"
        out.append(KeyDoc(key, _type_name(t), value, _unit(f.name, text), text, prefix.rstrip(".")))


def key_docs() -> Tuple[List[KeyDoc], List[Tuple[str, str]]]:
    """(every leaf key of the run schema, in schema order; the sections with their text)."""
    keys, sections = _key_docs()
    return list(keys), list(sections)


@functools.lru_cache(maxsize=1)
def _key_docs() -> Tuple[Tuple[KeyDoc, ...], Tuple[Tuple[str, str], ...]]:
    defaults = C.to_plain(C.compose([]))
    out: List[KeyDoc] = []
    sections: List[Tuple[str, str]] = [("", "top-level keys")]
    _walk(C.RunConfig, "", defaults, out, sections)
    return tuple(out), tuple(sections)


def undocumented() -> List[str]:
    """The leaf keys of the schema that have no text (a test asserts this is empty)."""
    return [k.key for k in key_docs()[0] if not k.text.strip()]


def group_options(conf: Optional[Path] = None) -> Dict[str, List[Tuple[str, str, List[str]]]]:
    """group -> [(option, its header comment, the keys it sets)] from the YAML files of ``conf/``."""
    import yaml   # local: only the docs build reads the group files this way

    conf = Path(conf) if conf else C.conf_dir()
    out: Dict[str, List[Tuple[str, str, List[str]]]] = {}
    for group in sorted(p for p in conf.iterdir() if p.is_dir()):
        rows = []
        for f in sorted(group.glob("*.yaml")):
            text = f.read_text()
            head = []
            for line in text.splitlines():
                if not line.startswith("#"):
                    break
                head.append(line.lstrip("#").strip())
            data = yaml.safe_load(text) or {}
            keys = sorted(k for k in C.flatten(data) if not k.startswith("defaults")) if isinstance(data, dict) else []
            rows.append((f.stem, " ".join(head), keys))
        out[group.name] = rows
    return out
