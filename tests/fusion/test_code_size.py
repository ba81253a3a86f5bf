"""Size limits of the fusion layer (issue 19): no function over 80 code lines, no class
over 350 lines, no ``_internals`` hand-over.

A function's *code lines* are its non-blank lines that are neither comments nor part
of a docstring (its own or a nested one); a class is measured in physical lines,
docstrings included.  The counter itself is checked on a hand-written snippet, so
that the limits cannot pass by counting nothing.
"""

import ast
import io
import tokenize
from pathlib import Path

FUSION = Path(__file__).resolve().parents[2] / "fusion"
MAX_FUNCTION_CODE_LINES = 80
MAX_CLASS_LINES = 350


def _docstring_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
                    and isinstance(first.value.value, str):
                lines.update(range(first.lineno, first.end_lineno + 1))
    return lines


def _code_lines(source: str) -> set[int]:
    """Lines holding a token that is not a comment, a newline or an indent (tokenize, so
    that a ``#`` inside a string is not taken for a comment), minus docstrings."""
    lines: set[int] = set()
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
            tokenize.ENDMARKER}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type not in skip:
            lines.update(range(tok.start[0], tok.end[0] + 1))
    return lines - _docstring_lines(ast.parse(source))


def _sizes(source: str) -> tuple[dict[str, int], dict[str, int]]:
    """``({function: code lines}, {class: physical lines})`` of a module's source."""
    tree = ast.parse(source)
    code = _code_lines(source)
    functions, classes = {}, {}
    for node in ast.walk(tree):
        span = set(range(node.lineno, node.end_lineno + 1)) if hasattr(node, "end_lineno") else set()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            functions[f"{node.name}:{node.lineno}"] = len(span & code)
        elif isinstance(node, ast.ClassDef):
            classes[node.name] = node.end_lineno - node.lineno + 1
    return functions, classes


def test_the_counter_counts_code_lines_only():
    source = '''
class A:
    """Doc
    of A."""

    def f(self, x):
        """Doc of f.

        Long.
        """
        # a comment
        y = x + 1  # trailing

        s = "# not a comment"
        return (y +
                1)
'''
    functions, classes = _sizes(source)
    assert list(functions.values()) == [5]  # def, y =, s =, return, the continuation
    assert classes == {"A": 15}


def test_no_function_over_80_code_lines_and_no_class_over_350_lines():
    too_long = []
    for path in sorted(FUSION.glob("*.py")):
        functions, classes = _sizes(path.read_text())
        too_long += [f"{path.name} def {k}: {v}" for k, v in functions.items() if v > MAX_FUNCTION_CODE_LINES]
        too_long += [f"{path.name} class {k}: {v}" for k, v in classes.items() if v > MAX_CLASS_LINES]
    assert len(list(FUSION.glob("*.py"))) >= 10
    assert not too_long, too_long


def test_no_internals_hand_over():
    hits = [p.name for p in FUSION.glob("*.py") if "_internals" in p.read_text()]
    assert not hits, hits
