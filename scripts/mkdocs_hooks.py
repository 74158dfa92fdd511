"""MkDocs hook: the CLI reference page is generated from ``hodata.cli.build_parser`` at build time."""

import argparse


def _cli_markdown() -> str:
    from hodata.cli import build_parser

    parser = build_parser()
    parser.prog = "hodata"
    out = ["```text", parser.format_help().rstrip(), "```"]
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in subs.choices.items():
        out += [f"## hodata {name}", "", "```text", sub.format_help().rstrip(), "```", ""]
    return "\n".join(out)


def on_page_markdown(markdown, page, config, files):
    if "<!-- hodata:cli -->" in markdown:
        return markdown.replace("<!-- hodata:cli -->", _cli_markdown())
    return markdown
