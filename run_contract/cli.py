"""Command-line conventions shared by every console script."""

from __future__ import annotations

import argparse
from typing import Any

from run_contract.config import parse_json


def json_object(text: str) -> dict[str, Any]:
    """An argparse type: a JSON object (``--env-kwargs``)."""
    try:
        return parse_json(text, dict)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Appends each option's real default to its help, as ``(default: X)``.

    Options whose default is ``None`` (resolved later, e.g. from the task or a config file)
    must say in their own help what they resolve to: the formatter leaves any help that
    already mentions a default alone, and never prints ``(default: None)``.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        unstated = action.default is None or action.default is argparse.SUPPRESS
        if "default" in text or unstated or action.required or not action.option_strings:
            return text
        if isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction):
            return text
        return f"{text} (default: %(default)s)"
