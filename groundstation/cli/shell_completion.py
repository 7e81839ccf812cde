"""``groundstation completion bash|zsh``: a completion script made from the command line's own
parser, so it never falls behind it.

``eval "$(groundstation completion bash)"`` in ``~/.bashrc`` (zsh: the same line in ``~/.zshrc``,
through bash's completion emulation). It completes the subcommands, their sub-subcommands (``bench
sim``, ``param get``), each one's options, an option's fixed choices (``--rerun spawn``), scenario
names after ``--scenario``, and file names elsewhere. Written here rather than with argcomplete,
which is not among the product's dependencies and would run Python on every Tab.
"""

from __future__ import annotations

import argparse
import shlex


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:                  # argparse's only view of its subcommands
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _options(parser: argparse.ArgumentParser) -> tuple[list[str], dict[str, list[str]]]:
    flags: list[str] = []
    choices: dict[str, list[str]] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            continue
        if not action.option_strings and action.choices:
            flags.extend(str(c) for c in action.choices)     # a positional's fixed words (``bash``)
        for flag in action.option_strings:
            flags.append(flag)
            if action.choices:
                choices[flag] = [str(c) for c in action.choices]
    return flags, choices


def _table(parser: argparse.ArgumentParser, path: str,
           out: dict[str, tuple[list[str], list[str], dict]]) -> None:
    subs = _subparsers(parser)
    flags, choices = _options(parser)
    out[path] = (sorted(subs), flags, choices)
    for name, sp in subs.items():
        _table(sp, f"{path} {name}".strip(), out)


def completion_script(parser: argparse.ArgumentParser, shell: str = "bash") -> str:
    """The bash completion function for ``parser`` (zsh: wrapped in bashcompinit)."""
    from groundstation.config.shipped_configs import SCENARIO_DIR

    table: dict[str, tuple[list[str], list[str], dict]] = {}
    _table(parser, "", table)
    scenarios = " ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
    cases = []
    for path, (subs, flags, choices) in sorted(table.items()):
        words = " ".join(subs + flags)
        choice_cases = "".join(
            f"            {shlex.quote(flag)}) COMPREPLY=($(compgen -W {shlex.quote(' '.join(values))} -- "
            f'"$cur")); return;;\n'
            for flag, values in sorted(choices.items()))
        cases.append(f"        {shlex.quote(path)})\n"
                     f'            case "$prev" in\n{choice_cases}'
                     f'            --scenario) COMPREPLY=($(compgen -W {shlex.quote(scenarios)} -- "$cur") '
                     f'$(compgen -f -- "$cur")); return;;\n'
                     f"            esac\n"
                     f"            words={shlex.quote(words)};;")
    body = "\n".join(cases)
    script = f"""# groundstation {shell} completion (groundstation completion {shell})
_groundstation() {{
    local cur prev path="" words w i
    cur="${{COMP_WORDS[COMP_CWORD]}}"
    prev="${{COMP_WORDS[COMP_CWORD-1]}}"
    for ((i = 1; i < COMP_CWORD; i++)); do
        w="${{COMP_WORDS[i]}}"
        [[ "$w" == -* ]] && continue
        if _groundstation_is_path "${{path:+$path }}$w"; then path="${{path:+$path }}$w"; fi
    done
    words=""
    case "$path" in
{body}
    esac
    COMPREPLY=($(compgen -W "$words" -- "$cur"))
    if [[ "$cur" != -* && ${{#COMPREPLY[@]}} -eq 0 ]]; then COMPREPLY=($(compgen -f -- "$cur")); fi
}}
_groundstation_is_path() {{
    case "$1" in
        {" | ".join(shlex.quote(p) for p in sorted(table) if p)}) return 0;;
    esac
    return 1
}}
complete -o filenames -F _groundstation groundstation
"""
    if shell == "zsh":
        script = "autoload -U +X bashcompinit && bashcompinit\n" + script
    return script
