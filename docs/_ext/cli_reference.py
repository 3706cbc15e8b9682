"""A Sphinx directive, ``cli-reference``, that writes every ``softshape`` command's usage and options from the
command line's own argparse parser, so the reference cannot fall behind the code."""

import argparse

from docutils import nodes
from sphinx.util.docutils import SphinxDirective


def _commands(parser: argparse.ArgumentParser, prefix: str = ""):
    """``(name, parser)`` of every command, a command's own commands (``camera import``) in its place."""
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for name, command in (actions[0].choices.items() if actions else []):
        if any(isinstance(a, argparse._SubParsersAction) for a in command._actions):
            yield from _commands(command, f"{prefix}{name} ")
        else:
            yield f"{prefix}{name}", command


class CliReference(SphinxDirective):
    def run(self):
        from softshape_jax import cli

        parser = cli._parser()
        sections = []
        for name, command in _commands(parser):
            section = nodes.section(ids=[f"softshape-{name.replace(' ', '-')}"])
            section += nodes.title(text=f"softshape {name}")
            if command.description:
                section += nodes.paragraph(text=command.description)
            section += nodes.literal_block(text=command.format_usage().strip())
            items = nodes.bullet_list()
            for action in command._actions:
                if isinstance(action, argparse._HelpAction):
                    continue
                flags = ", ".join(action.option_strings) or action.dest
                if action.choices:
                    flags += " {" + ",".join(map(str, action.choices)) + "}"
                elif action.nargs != 0 and action.option_strings:
                    flags += f" {action.metavar or action.dest.upper()}"
                text = (action.help or "").replace("%%", "%")
                if action.default not in (None, False, argparse.SUPPRESS) and action.option_strings:
                    text += f" (default: {action.default})"
                item = nodes.list_item()
                paragraph = nodes.paragraph()
                paragraph += nodes.literal(text=flags)
                paragraph += nodes.Text(f": {text}" if text else "")
                item += paragraph
                items += item
            section += items
            sections.append(section)
        return sections


def setup(app):
    app.add_directive("cli-reference", CliReference)
    return {"parallel_read_safe": True}
