"""Rewrites Python 3.12 type-parameter syntax (PEP 695) in a package tree into its Python 3.11
equivalent, in place, so a package whose only 3.12 need is that syntax imports on 3.11:
  type X = Y                 ->  X = Y
  class C[T, U](Base): ...   ->  T = TypeVar("T"); U = TypeVar("U"); class C(Base, Generic[T, U])
  def f[T: Bound](...): ...  ->  T = TypeVar("T", bound=Bound); def f(...)
TypeVars go before the definition's decorators. Only files that do not compile are touched;
each change is printed, and a file that still does not compile is an error (exit 1).
Used by tools/lerobot_venv.sh --backport (lerobot 0.6 on Debian 12's Python 3.11); never by
alignsim itself.

Usage: python pep695_backport.py [--package NAME] DIR   (rewrites DIR/NAME, or DIR)
"""

import os
import re
import sys

ALIAS = re.compile(r"^(\s*)type (\w+)(?:\[[^\]]*\])? = (.*)$")
CLASS = re.compile(r"^(\s*)class (\w+)\[([^\]]*)\](?:\((.*)\))?:(.*)$")
DEF = re.compile(r"^(\s*)(async )?def (\w+)\[([^\]]*)\]\((.*)$")


def type_vars(params, indent):
    lines, names = [], []
    for param in (p.strip() for p in params.split(",")):
        if not param:
            continue
        name, _, bound = (x.strip() for x in param.partition(":"))
        names.append(name)
        extra = f", bound={bound}" if bound else ""
        lines.append(f'{indent}{name} = __import__("typing").TypeVar("{name}"{extra})')
    return lines, names


def insert_before_decorators(out, lines, indent):
    at = len(out)
    while at > 0 and out[at - 1].startswith(indent + "@"):
        at -= 1
    out[at:at] = lines


def rewrite(path, source):
    out = []
    for line in source.split("\n"):
        if m := ALIAS.match(line):
            out.append(f"{m.group(1)}{m.group(2)} = {m.group(3)}")
            print(f"{path}: type alias {m.group(2)}")
        elif m := CLASS.match(line):
            indent, name, params, bases, rest = m.groups()
            lines, names = type_vars(params, indent)
            insert_before_decorators(out, lines, indent)
            generic = f'__import__("typing").Generic[{", ".join(names)}]'
            out.append(f"{indent}class {name}({bases + ', ' if bases else ''}{generic}):{rest}")
            print(f"{path}: generic class {name}[{params}]")
        elif m := DEF.match(line):
            indent, is_async, name, params, rest = m.groups()
            lines, _ = type_vars(params, indent)
            insert_before_decorators(out, lines, indent)
            out.append(f"{indent}{is_async or ''}def {name}({rest}")
            print(f"{path}: generic function {name}[{params}]")
        else:
            out.append(line)
    return "\n".join(out)


def main(root):
    failed = 0
    for directory, _, files in os.walk(root):
        for file in sorted(files):
            if not file.endswith(".py"):
                continue
            path = os.path.join(directory, file)
            with open(path, encoding="utf-8") as f:
                source = f.read()
            try:
                compile(source, path, "exec")
                continue
            except SyntaxError:
                pass
            new = rewrite(path, source)
            try:
                compile(new, path, "exec")
            except SyntaxError as e:
                print(f"{path}:{e.lineno}: still not Python 3.11: {e.msg}", file=sys.stderr)
                failed += 1
                continue
            with open(path, "w", encoding="utf-8") as f:
                f.write(new)
    return 1 if failed else 0


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) == 3 and args[0] == "--package":
        sys.exit(main(os.path.join(args[2], args[1])))
    if len(args) != 1:
        sys.exit(__doc__)
    sys.exit(main(args[0]))
