"""The suite's own hygiene: at most 5 tests sleep on the wall clock (issue 16).

A test that sleeps a fixed time and then assumes that something has happened (discovery finished, a message
arrived, a worker is busy) is flaky on a slower machine; such a test waits on the condition itself instead
(``busutil.wait_until`` / ``busutil.wait_for_matching``, a queue or an event with a generous deadline). Only tests
whose subject *is* time may sleep, and each is named in :data:`ALLOWED` with its reason.

How sleeps are found (``ast``, no imports): every call of ``time.sleep`` / ``asyncio.sleep`` (under any alias,
``from time import sleep`` included) in every ``tests/**/*.py``, also inside code held in string literals that
a test runs in a child process (``python -c CODE``; f-strings too). ``sleep(0)`` (a bare yield to other threads or
tasks, no waiting) does not count. A sleep belongs to the top-level function, class or constant that holds it; a
test function sleeps when it, a fixture it names as a parameter, or any top-level name of its file it reaches
through references does. A sleep in a helper module (not ``test_*.py``: busutil, live_stack, conftest, ...) counts
on its own, since any test may call it; the one exception is :data:`POLL_HELPER`, the shared polling loop.
"""

from __future__ import annotations

import ast
import textwrap
from collections.abc import Iterator
from pathlib import Path

TESTS = Path(__file__).resolve().parent
MAX_SLEEPING_TESTS = 5
POLL_HELPER = "busutil.py::wait_until"  # the suite's one polling loop (a short step between two checks)

# test (path relative to tests/ :: function) -> why it may sleep on the wall clock.
ALLOWED: dict[str, str] = {
    "reliability/test_two_hosts.py::test_two_hosts_survive_a_2s_link_cut":
        "its subject is time: the link between two hosts is held down for CUT_S seconds, around steady seconds",
    "services/bench/test_link_relay.py::test_delay_is_applied_per_direction":
        "its subject is time: it measures the relay's added one-way delays, its probes spaced 10 ms apart",
}

_SLEEPY_MODULES = ("time", "asyncio")


def _is_zero(node: ast.AST) -> bool:
    return isinstance(node, ast.Constant) and not isinstance(node.value, bool) and node.value == 0


class _Aliases:
    """The names under which a module (or its body) reaches ``time`` / ``asyncio`` and their ``sleep``."""

    def __init__(self, tree: ast.AST, modules: set[str] | None = None) -> None:
        self.modules: set[str] = set(modules or ())  # names bound to the time or asyncio module
        self.functions: set[str] = set()  # names bound to time.sleep or asyncio.sleep
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in _SLEEPY_MODULES:
                        self.modules.add(a.asname or a.name)
            elif isinstance(node, ast.ImportFrom) and node.module in _SLEEPY_MODULES:
                for a in node.names:
                    if a.name == "sleep":
                        self.functions.add(a.asname or a.name)

    def is_sleep(self, func: ast.AST) -> bool:
        if isinstance(func, ast.Attribute) and func.attr == "sleep":
            module = func.value
            if isinstance(module, ast.Call) and isinstance(module.func, ast.Name) and module.func.id == "__import__":
                return bool(module.args) and isinstance(module.args[0], ast.Constant) and (
                    module.args[0].value in _SLEEPY_MODULES)  # __import__("time").sleep
            return isinstance(module, ast.Name) and module.id in self.modules
        return isinstance(func, ast.Name) and func.id in self.functions


def _embedded_code(node: ast.AST) -> ast.Module | None:
    """The Python code in a string literal (or an f-string, its fields read as plain names), if it parses."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        text = node.value
    elif isinstance(node, ast.JoinedStr):
        text = "".join(v.value if isinstance(v, ast.Constant) else "_field" for v in node.values)
    else:
        return None
    if "sleep" not in text:
        return None
    try:
        return ast.parse(textwrap.dedent(text))
    except SyntaxError:
        return None


def sleep_lines(tree: ast.AST, aliases: _Aliases) -> Iterator[int]:
    """Line numbers (in ``tree``'s file) of the wall-clock sleeps in ``tree``, embedded code included; a sleep
    function handed on without a call (``sleep=time.sleep``) counts too."""
    called = {id(n.func) for n in ast.walk(tree) if isinstance(n, ast.Call)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and aliases.is_sleep(node.func):
            if not (len(node.args) == 1 and not node.keywords and _is_zero(node.args[0])):
                yield node.lineno
        elif (isinstance(node, (ast.Attribute, ast.Name)) and isinstance(node.ctx, ast.Load)
              and id(node) not in called and aliases.is_sleep(node)):
            yield node.lineno
        if (code := _embedded_code(node)) is not None:
            inner = _Aliases(code, set(_SLEEPY_MODULES))  # a child's code may lean on a prelude's imports
            for line in sleep_lines(code, inner):
                yield node.lineno + line - 1


def _references(node: ast.AST) -> set[str]:
    names = {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):  # fixtures, by parameter name
        args = node.args
        names |= {a.arg for a in (*args.posonlyargs, *args.args, *args.kwonlyargs)}
    return names


def _top_level(tree: ast.Module) -> dict[str, ast.AST]:
    named: dict[str, ast.AST] = {}
    for stmt in tree.body:
        if isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            named[stmt.name] = stmt
        elif isinstance(stmt, (ast.Assign, ast.AnnAssign)):
            targets = stmt.targets if isinstance(stmt, ast.Assign) else [stmt.target]
            for t in targets:
                for n in ast.walk(t):
                    if isinstance(n, ast.Name):
                        named[n.id] = stmt
    return named


def sleeping_tests(source: str, rel: str) -> dict[str, list[int]]:
    """``{"REL::name": [line, ...]}``: the tests of one file that sleep (with the lines of the sleeps they reach)
    and the sleeping top-level names that no test of the file reaches (a helper module's sleeps are all such)."""
    tree = ast.parse(source)
    aliases = _Aliases(tree)
    named = _top_level(tree)
    owners: dict[str, list[int]] = {}  # top-level name -> the sleep lines in it
    for name, node in named.items():
        lines = sorted(set(sleep_lines(node, aliases)))
        if lines:
            owners.setdefault(name, []).extend(lines)
    held = {ln for lines in owners.values() for ln in lines}
    loose = sorted(set(sleep_lines(tree, aliases)) - held)  # module-level statements
    found: dict[str, list[int]] = {f"{rel}::<module>": loose} if loose else {}
    is_test_file = Path(rel).name.startswith("test_")
    tests = [n for n, node in named.items() if is_test_file and (
        (n.startswith("test") and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)))
        or (n.startswith("Test") and isinstance(node, ast.ClassDef)))]
    reached_owners: set[str] = set()
    for test in tests:
        seen, todo = {test}, [test]
        while todo:
            for ref in _references(named[todo.pop()]):
                if ref in named and ref not in seen:
                    seen.add(ref)
                    todo.append(ref)
        hit = sorted(seen & set(owners))
        if hit:
            reached_owners.update(hit)
            found[f"{rel}::{test}"] = sorted({ln for h in hit for ln in owners[h]})
    for name in sorted(set(owners) - reached_owners):
        found[f"{rel}::{name}"] = owners[name]
    found.pop(POLL_HELPER, None)
    return found


def scan(root: Path = TESTS) -> dict[str, list[int]]:
    found: dict[str, list[int]] = {}
    for path in sorted(root.rglob("*.py")):
        if "__pycache__" in path.parts or path == Path(__file__).resolve():
            continue  # (this file's own examples of sleeps are strings for the scan's self-test)
        found.update(sleeping_tests(path.read_text(), path.relative_to(root).as_posix()))
    return found


def test_no_more_than_five_tests_sleep_on_the_wall_clock():
    found = scan()
    assert len(ALLOWED) <= MAX_SLEEPING_TESTS, f"the allow-list names {len(ALLOWED)} tests; the bar is 5"
    new = {k: v for k, v in found.items() if k not in ALLOWED}
    assert not new, (
        "these tests sleep on the wall clock (tests/ path::name -> lines); wait on the condition itself with "
        f"busutil.wait_until / wait_for_matching, a queue or an event instead: {new}")
    stale = sorted(set(ALLOWED) - set(found))
    assert not stale, f"allow-listed but no longer sleeping (remove them from ALLOWED): {stale}"


def test_the_scan_finds_sleeps_however_they_are_reached():
    source = textwrap.dedent('''
        import asyncio
        import time as clock
        from time import sleep as nap
        import pytest

        CHILD = """
            import time
            time.sleep(1)
        """

        def _helper():
            clock.sleep(0.1)

        def _clean():
            asyncio.sleep(0)  # a yield, not a wait
            return 1

        class Box:
            def pause(self):
                nap(0.2)

        @pytest.fixture
        def slow_fixture():
            yield asyncio.sleep(0.5)

        def _spawn(code):
            return code

        def test_direct():
            clock.sleep(1)

        def test_through_helper():
            _helper()

        def test_through_a_class():
            Box().pause()

        def test_through_a_fixture(slow_fixture):
            pass

        def test_child_code():
            _spawn(CHILD)

        def test_f_string_child(tmp_path):
            _spawn(f"""import time; time.sleep({tmp_path!r} and 1)""")

        def test_clean():
            assert _clean() == 1

        def test_hands_a_sleep_on(tmp_path):
            _spawn(dict(pause=clock.sleep))

        def test_imports_it_inline():
            __import__("asyncio").sleep(1)

        def _unused():
            clock.sleep(3)  # reached by no test: still counted, as the helper's own entry
    ''')
    found = sleeping_tests(source, "x/test_fake.py")
    assert set(found) == {f"x/test_fake.py::{n}" for n in (
        "test_direct", "test_through_helper", "test_through_a_class", "test_through_a_fixture", "test_child_code",
        "test_f_string_child", "test_hands_a_sleep_on", "test_imports_it_inline", "_unused")}, found
    assert found["x/test_fake.py::test_through_helper"] == [13], found  # the helper's line
    helper = sleeping_tests("import time\n\ndef pause():\n    time.sleep(1)\n", "x/util.py")
    assert helper == {"x/util.py::pause": [4]}, "a helper module's sleep counts on its own"
    assert sleeping_tests("import time\n\ndef wait_until():\n    time.sleep(1)\n", "busutil.py") == {}
