"""Safe cut expressions such as ``"s2n > 10 & T_ratio > 0.5 & flags == 0"``.

A cut is parsed with :mod:`ast` and checked against a whitelist: names, numbers,
comparisons (chained ones too), ``&``, ``|``, ``~``, parentheses and unary minus.
Python's ``eval`` is never used. As in ``pandas.eval``, ``&``/``|``/``~`` bind more
loosely than comparisons, so ``s2n > 10 & flags == 0`` means
``(s2n > 10) & (flags == 0)``; between integers they act bitwise, so
``(flags & 4) == 0`` tests a bit. ``and``/``or``/``not`` are accepted as synonyms.

A cut is evaluated *per metacal type*: each per-type quantity ``q``
(:data:`mcalflow.schema.TYPE_QUANTITIES`: ``flags, e1, e2, T, T_ratio, s2n, flux``)
binds to column ``{q}_{t}``; every other name binds to the table column of that name
(``psf_T``, ``mfrac``, ``ra``, ...). Note that ``flags`` therefore means the per-type
``flags_{t}`` (which already includes the object flags). ``""``, ``None`` and ``"all"``
mean no cut.
"""

from __future__ import annotations

import ast
import io
import operator
import tokenize
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache, reduce

import numpy as np

from mcalflow.config import TYPES
from mcalflow.errors import CutError
from mcalflow.schema import TYPE_QUANTITIES, catalog_schema
from mcalflow.stats.table import as_columns

#: label of the empty cut
NO_CUT = "all"
#: longest cut expression accepted: far beyond any real selection, and it bounds the
#: parser's memory (a 1e6-character expression made ``ast.parse`` raise MemoryError)
MAX_CUT_LENGTH = 4096
#: deepest nesting accepted (parentheses, ``~``, unary minus), well below the depth at
#: which Python's parser and our recursive checks run out of stack
MAX_CUT_DEPTH = 64
#: integer-valued column name stems (for :func:`check_cuts` on a list of names)
_INT_NAMES = ("flags", "id", "patch")

_LOGICAL = {"&": "and", "|": "or", "~": "not"}
_COMPARE = {
    ast.Lt: operator.lt,
    ast.LtE: operator.le,
    ast.Gt: operator.gt,
    ast.GtE: operator.ge,
    ast.Eq: operator.eq,
    ast.NotEq: operator.ne,
}
_DESCRIBE = {
    ast.Call: "function call",
    ast.Attribute: "attribute access",
    ast.Subscript: "subscript",
    ast.Lambda: "lambda",
    ast.BinOp: "arithmetic",
    ast.IfExp: "conditional expression",
    ast.NamedExpr: "assignment",
    ast.List: "list",
    ast.Tuple: "tuple",
    ast.Dict: "dict",
    ast.Set: "set",
    ast.JoinedStr: "f-string",
    ast.Starred: "starred expression",
}


@dataclass(frozen=True)
class Cut:
    """A parsed, validated cut expression (immutable; build with :func:`parse_cut`)."""

    label: str
    tree: ast.Expression | None
    names: frozenset[str]

    @property
    def is_all(self) -> bool:
        """True for the empty cut (every object passes)."""
        return self.tree is None

    def columns(self, types: Sequence[str] = TYPES) -> list[str]:
        """Table columns this cut reads when evaluated for each of ``types``."""
        return cut_columns(self, types)

    def evaluate(self, table, mtype: str) -> np.ndarray:
        """Boolean mask of rows passing the cut evaluated with type ``mtype``.

        Parameters
        ----------
        table : pyarrow.Table, pandas.DataFrame, mapping of arrays or Columns
            The catalog (only the needed columns are read).
        mtype : str
            Metacal type whose per-type quantities are bound.
        """
        cols = as_columns(table)
        if self.tree is None:
            return np.ones(cols.nrows, dtype=bool)
        resolve = _resolver(self.label, mtype, cols.names)
        try:
            out = _evaluate(self.tree.body, lambda name: cols[resolve(name)], self.label)
        except TypeError as err:  # numpy refuses e.g. unary minus of a boolean
            raise CutError(f"cut {self.label!r} cannot be evaluated: {err}", self.label) from None
        out = np.asarray(out)
        if out.dtype != np.bool_:
            raise CutError(
                f"cut {self.label!r} does not evaluate to a boolean (got {out.dtype}); "
                "use a comparison such as 's2n > 10'",
                self.label,
            )
        return np.broadcast_to(out, (cols.nrows,)).copy() if out.ndim == 0 else out


def is_no_cut(expr) -> bool:
    """True if ``expr`` means "no cut" (None, empty/blank string or ``"all"``)."""
    return expr is None or (isinstance(expr, str) and expr.strip().lower() in ("", NO_CUT))


@lru_cache(maxsize=256)
def _parse(expr: str) -> Cut:
    if is_no_cut(expr):
        return Cut(NO_CUT, None, frozenset())
    if len(expr) > MAX_CUT_LENGTH:
        raise CutError(f"cut expression of {len(expr)} characters is too long "
                       f"(at most {MAX_CUT_LENGTH})", expr[:80] + "...")
    src, omap = _rewrite(expr)
    try:
        tree = ast.parse(src, mode="eval")
    except (RecursionError, MemoryError):
        raise CutError(f"cut expression is too deeply nested (at most {MAX_CUT_DEPTH} levels)",
                       expr[:80]) from None
    except SyntaxError as exc:
        col = max((exc.offset or 1) - 1, 0)
        pos = omap[min(col, len(omap) - 1)]
        rest = expr[pos:].split()
        token = rest[0] if rest else expr.split()[-1]
        where = f"{token!r} (character {pos})" if rest else f"end of expression after {token!r}"
        raise CutError(f"invalid cut {expr!r}: syntax error at {where}", expr, token) from None
    if _depth(tree.body) > MAX_CUT_DEPTH:
        raise CutError(f"cut expression is too deeply nested (at most {MAX_CUT_DEPTH} levels)",
                       expr[:80])
    names: set[str] = set()
    _validate(tree.body, expr, src, omap, names)
    return Cut(expr, tree, frozenset(names))


def _depth(node: ast.AST) -> int:
    """Nesting depth of an expression tree (iterative: no recursion limit to hit)."""
    deepest, stack = 0, [(node, 1)]
    while stack:
        node, d = stack.pop()
        deepest = max(deepest, d)
        stack.extend((child, d + 1) for child in ast.iter_child_nodes(node))
    return deepest


def parse_cut(expr: str | Cut | None) -> Cut:
    """Parse and validate a cut expression.

    Parameters
    ----------
    expr : str, Cut or None
        E.g. ``"s2n > 10 & T_ratio > 0.5 & flags == 0"``; ``None``, ``""`` or ``"all"``
        for no cut.

    Returns
    -------
    Cut

    Raises
    ------
    CutError
        Naming the bad token if the expression is not in the whitelist.
    """
    if isinstance(expr, Cut):
        return expr
    if expr is not None and not isinstance(expr, str):
        raise CutError(f"a cut must be a string, got {type(expr).__name__}", repr(expr))
    return _parse(NO_CUT if is_no_cut(expr) else expr.strip())


def parse_cuts(cuts: str | Cut | None | Iterable[str | Cut | None]) -> list[Cut]:
    """Parse a cut or a sequence of cuts; labels must be unique."""
    if cuts is None or isinstance(cuts, str | Cut):
        cuts = [cuts]
    parsed = [parse_cut(c) for c in cuts]
    labels = [c.label for c in parsed]
    dupes = sorted({x for x in labels if labels.count(x) > 1})
    if dupes:
        raise CutError(f"duplicate cuts {dupes}", str(dupes[0]), dupes[0])
    if not parsed:
        raise CutError("no cuts given (use 'all' for no cut)", "")
    return parsed


def check_cuts(cuts, columns: Iterable[str] | None = None) -> list[Cut]:
    """Parse cuts and check that each evaluates to a boolean on a table with ``columns``.

    This is the whole check a cut gets before any work: syntax, whitelist, names
    against the columns (per-type quantities for every type) and a boolean result
    (``"s2n"`` alone or ``"-(s2n > 10)"`` are refused), so a bad cut never reaches
    the workers.

    Parameters
    ----------
    cuts : str, Cut or sequence of them
    columns : iterable of str, optional
        Column names of the table the cuts will see (default: the catalog schema).

    Returns
    -------
    list of Cut

    Raises
    ------
    CutError
    """
    parsed = parse_cuts(cuts)
    if columns is None:
        probe = catalog_schema().empty_table()  # the catalog's own column types
    else:
        probe = {name: np.zeros(1, dtype=np.int64 if name.split("_")[0] in _INT_NAMES
                                else np.float64) for name in columns}
    for cut in parsed:
        for t in TYPES:
            cut.evaluate(probe, t)
    return parsed


def cut_columns(cuts, types: Sequence[str] = TYPES) -> list[str]:
    """Columns needed to evaluate ``cuts`` (one or many) for each of ``types``.

    Per-type quantities expand to ``{q}_{t}`` for every type; other names are
    returned as they are. Sorted, without duplicates.
    """
    out: set[str] = set()
    for cut in parse_cuts(cuts):
        for name in cut.names:
            if name in TYPE_QUANTITIES:
                out.update(f"{name}_{t}" for t in types)
            else:
                out.add(name)
    return sorted(out)


def _resolver(label: str, mtype: str, columns: Sequence[str]) -> Callable[[str], str]:
    available = set(columns)

    def resolve(name: str) -> str:
        if name in TYPE_QUANTITIES:
            return f"{name}_{mtype}"
        if name in available and name not in TYPE_QUANTITIES:
            return name
        object_cols = sorted(c for c in available if not _is_type_column(c))
        allowed = sorted(TYPE_QUANTITIES) + object_cols
        raise CutError(
            f"unknown name {name!r} in cut {label!r}; allowed: per-type quantities "
            f"{sorted(TYPE_QUANTITIES)} and table columns {object_cols}",
            label,
            name,
            allowed,
        )

    return resolve


def _is_type_column(name: str) -> bool:
    return any(name == f"{q}_{t}" for q in TYPE_QUANTITIES for t in TYPES)


def _rewrite(expr: str) -> tuple[str, list[int]]:
    """Replace ``& | ~`` by ``and or not`` (looser than comparisons).

    Returns the new source and, for every character of it (plus one past the end),
    the index of the original character it came from, so errors quote the original.
    """
    expr = expr.replace("\n", " ").replace("\r", " ")
    pieces: list[str] = []
    omap: list[int] = []
    last = 0
    try:
        for tok in tokenize.generate_tokens(io.StringIO(expr).readline):
            if tok.type == tokenize.ERRORTOKEN and not tok.string.isspace():
                raise CutError(f"invalid cut {expr!r}: bad token {tok.string!r}", expr, tok.string)
            if tok.type == tokenize.OP and tok.string in _LOGICAL:
                c = tok.start[1]
                pieces.append(expr[last:c])
                omap.extend(range(last, c))
                word = f" {_LOGICAL[tok.string]} "
                pieces.append(word)
                omap.extend([c] * len(word))
                last = c + 1
    except tokenize.TokenError as exc:
        raise CutError(f"invalid cut {expr!r}: {exc.args[0]}", expr, expr) from None
    except SyntaxError as exc:  # some Python versions raise this from tokenize
        raise CutError(f"invalid cut {expr!r}: {exc.msg}", expr, exc.text) from None
    pieces.append(expr[last:])
    omap.extend(range(last, len(expr) + 1))
    # parenthesise so a leading " not " is not an indentation error
    return "(" + "".join(pieces) + ")", [0, *omap, len(expr)]


def _segment(node: ast.AST, expr: str, omap: list[int]) -> str:
    start = omap[node.col_offset]
    end = omap[node.end_col_offset] if node.end_col_offset is not None else len(expr)
    return expr[start:end].strip() or expr


def _validate(node: ast.AST, expr: str, src: str, omap: list[int], names: set[str]) -> None:
    def bad(what: str) -> CutError:
        token = _segment(node, expr, omap)
        return CutError(f"{what} not allowed in cut {expr!r}: {token!r}", expr, token)

    if isinstance(node, ast.BoolOp):
        for v in node.values:
            _validate(v, expr, src, omap, names)
    elif isinstance(node, ast.UnaryOp):
        if not isinstance(node.op, ast.Not | ast.USub | ast.UAdd):
            raise bad(f"operator {type(node.op).__name__}")
        _validate(node.operand, expr, src, omap, names)
    elif isinstance(node, ast.Compare):
        for op in node.ops:
            if type(op) not in _COMPARE:
                raise bad(f"comparison operator {type(op).__name__}")
        for v in (node.left, *node.comparators):
            _validate(v, expr, src, omap, names)
    elif isinstance(node, ast.Name):
        names.add(node.id)
    elif isinstance(node, ast.Constant):
        if not isinstance(node.value, int | float) or isinstance(node.value, complex):
            kind = "string constant" if isinstance(node.value, str | bytes) else "constant"
            raise bad(kind)
    else:
        raise bad(_DESCRIBE.get(type(node), type(node).__name__))


def _logical(op: Callable, values: list, label: str):
    for v in values:
        dtype = np.asarray(v).dtype
        if not (dtype == np.bool_ or np.issubdtype(dtype, np.integer)):
            raise CutError(
                f"'&', '|' and '~' need boolean or integer operands in cut {label!r} "
                f"(got {dtype}); did you forget a comparison?",
                label,
            )
    return reduce(op, values)


def _evaluate(node: ast.AST, get: Callable[[str], np.ndarray], label: str):
    if isinstance(node, ast.BoolOp):
        vals = [_evaluate(v, get, label) for v in node.values]
        op = np.bitwise_and if isinstance(node.op, ast.And) else np.bitwise_or
        return _logical(op, vals, label)
    if isinstance(node, ast.UnaryOp):
        val = _evaluate(node.operand, get, label)
        if isinstance(node.op, ast.Not):
            return np.invert(_logical(lambda a: a, [val], label))
        return -val if isinstance(node.op, ast.USub) else +val
    if isinstance(node, ast.Compare):
        left = _evaluate(node.left, get, label)
        result = None
        for op, right_node in zip(node.ops, node.comparators, strict=True):
            right = _evaluate(right_node, get, label)
            term = _COMPARE[type(op)](left, right)
            result = term if result is None else result & term
            left = right
        return result
    if isinstance(node, ast.Name):
        return get(node.id)
    if isinstance(node, ast.Constant):
        return node.value
    raise AssertionError(f"unvalidated node {type(node).__name__}")  # pragma: no cover
