"""The command reference of the documentation site, generated from the Typer app (never written twice).

A MkDocs hook (``mkdocs.yml``: ``hooks: [koop/cli_reference.py]``): a page line ``<!-- koop-cli NAME -->``
becomes the Markdown of ``koop NAME`` and of each of its subcommands - its help, its usage line and a table
of its arguments and options, read from the click command that ``typer.main.get_command(cli.app)`` builds,
the same object ``koop NAME --help`` prints. Importing this module does nothing: the app is built on the
first page that asks for it (``cli`` itself imports neither Taichi nor torch).
"""

from __future__ import annotations

import re
from functools import lru_cache

MARKER = re.compile(r"^<!-- koop-cli ?([\w ]*) -->$", re.M)


@lru_cache(maxsize=1)
def root():
    """The ``koop`` click group (built once)."""
    import typer

    import cli

    return typer.main.get_command(cli.app)


def command(path: str = ""):
    """The click command at ``path`` (``""``: ``koop`` itself; ``"mpc analyze"``)."""
    cmd = root()
    for name in path.split():
        cmd = cmd.commands[name]
    return cmd


def _record(p, ctx) -> tuple[str, str, str]:
    """(names and metavar, help, default) of one parameter, from the help record ``--help`` prints."""
    rec = p.get_help_record(ctx)
    if rec is None:  # an argument: click lists none, typer's help does
        name = p.human_readable_name if hasattr(p, "human_readable_name") else p.name
        return f"`{str(name).upper()}`", getattr(p, "help", "") or "", ""
    names, text = rec
    default = ""
    if (m := re.search(r"\s*\[(?:default: ([^\]]*)|(required))\]", text)):
        default = f"`{m.group(1)}`" if m.group(1) else ""
        text = (("(required) " if m.group(2) else "") + text[:m.start()] + text[m.end():]).strip()
    return f"`{names}`", text, default


def _cell(text: str) -> str:
    return " ".join((text or "").split()).replace("|", "\\|")


def markdown(path: str = "", level: int = 2) -> str:
    """``koop PATH`` and its subcommands as Markdown: help, usage, and the options' table."""
    cmd = command(path)
    prog = " ".join(["koop", *path.split()])
    ctx = cmd.make_context(prog, ["--help"], resilient_parsing=True)
    lines = [f"{'#' * level} `{prog}`", ""]
    help_text = (cmd.help or "").split("\f")[0].strip()
    if help_text:
        lines += [help_text, ""]
    lines += ["```text", " ".join([prog, *cmd.collect_usage_pieces(ctx)]), "```", ""]
    params = [p for p in cmd.get_params(ctx) if not getattr(p, "hidden", False)]
    if params:
        lines += ["| argument / option | what | default |", "|---|---|---|"]
        for p in params:
            names, what, default = _record(p, ctx)
            lines.append(f"| {names} | {_cell(what)} | {default} |")
        lines.append("")
    subs = getattr(cmd, "commands", {})
    if subs:
        lines += [f"Subcommands: {', '.join(f'`{prog} {n}`' for n in sorted(subs))}.", ""]
        for n in sorted(subs):
            lines.append(markdown(f"{path} {n}".strip(), level + 1))
    return "\n".join(lines)


def top_level() -> list[str]:
    """The names of ``koop``'s commands and groups."""
    return sorted(root().commands)


def on_page_markdown(text: str, page=None, config=None, files=None) -> str:  # the MkDocs hook
    """Replace each ``<!-- koop-cli NAME -->`` line by the generated reference of ``koop NAME``."""
    return MARKER.sub(lambda m: markdown(m.group(1).strip(), 1 if m.group(1).strip() else 2), text)


if __name__ == "__main__":  # python -m koop.cli_reference [NAME ...]: print one command's page
    import sys

    print(markdown(" ".join(sys.argv[1:])))
