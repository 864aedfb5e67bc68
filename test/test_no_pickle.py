"""Weights and maps load without pickle: no pickle imports, torch.load only with weights_only,
numpy loads never allow pickles, and no shell execution of user-supplied paths."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = [ROOT / 'hotfloc_core', ROOT / 'hotfloc_ros']


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            yield node


def _name(func: ast.AST) -> str:
    if isinstance(func, ast.Attribute):
        return f'{_name(func.value)}.{func.attr}'
    if isinstance(func, ast.Name):
        return func.id
    return ''


def _kw(call: ast.Call, key: str):
    for k in call.keywords:
        if k.arg == key and isinstance(k.value, ast.Constant):
            return k.value.value
    return None


def test_no_unsafe_deserialisation_or_shell():
    problems = []
    files = [f for pkg in PACKAGES for f in pkg.rglob('*.py')]
    assert files
    for f in files:
        tree = ast.parse(f.read_text(), filename=str(f))
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] + [getattr(node, 'module', '') or '']
                if any(n.split('.')[0] in ('pickle', 'dill', 'cloudpickle', 'joblib')
                       for n in names):
                    problems.append(f'{f}: imports a pickle library')
        for call in _calls(tree):
            name = _name(call.func)
            if name.endswith('torch.load') and _kw(call, 'weights_only') is not True:
                problems.append(f'{f}:{call.lineno}: torch.load without weights_only=True')
            if name in ('np.load', 'numpy.load') and _kw(call, 'allow_pickle') is True:
                problems.append(f'{f}:{call.lineno}: np.load(allow_pickle=True)')
            if name in ('os.system', 'os.popen') or (
                    name.startswith('subprocess.') and _kw(call, 'shell') is True):
                problems.append(f'{f}:{call.lineno}: shell execution')
            if name in ('eval', 'exec'):
                problems.append(f'{f}:{call.lineno}: eval/exec')
    assert problems == []
