"""The command line as PETSc reads it: options files expanded (nested ones found
beside the including file), and argv-like tokens split into (name, value)
pairs by PETSc's own rule for what is an option name (PetscOptionsValidKey):
'-name' or '--name' starting with a letter, and not a number ('-1,-1', '-0.5',
'-inf' and '-nan' are values).  The program, the study tool and the scripts
under runs/ all use this one tokenizer.
"""
import os

from ..errors import InputError, OptionsFileError


def options_files(argv):
    return [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "-options_file"]


# options whose value is a file: in an options file, a path that does not exist
# relative to the working directory is taken relative to the options file
FILE_OPTIONS = ("-obstacle_file", "-pin_keyframes")


def _resolve_beside(value, options_path):
    """`value` if it exists from the working directory, else the first of the
    options file's directory and its ancestors that holds it (so that
    `options/data/x.ply` in options/F.opts works from any directory)."""
    if os.path.exists(value) or os.path.isabs(value):
        return value
    d = os.path.dirname(os.path.abspath(options_path))
    for _ in range(4):
        alt = os.path.join(d, value)
        if os.path.exists(alt):
            return alt
        d = os.path.dirname(d)
    return value


def _expand_file(path, seen):
    """Tokens of a PETSc options file, with nested -options_file lines expanded in
    place.  A nested path is taken relative to the working directory, else to the
    including file's directory, so layered files work from any directory."""
    real = os.path.realpath(path)
    if real in seen:
        raise OptionsFileError(f"-options_file: '{path}' includes itself")
    tokens = []
    with open(path) as f:
        for line in f:
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split(None, 1)
            if parts[0] == "-options_file":
                if len(parts) < 2:
                    raise OptionsFileError(f"-options_file: a file name is required (in '{path}')")
                inc = parts[1].strip()
                if not os.path.isfile(inc):
                    alt = os.path.join(os.path.dirname(path), inc)
                    if not os.path.isfile(alt):
                        alt = os.path.join(os.path.dirname(path), os.path.basename(inc))
                    if not os.path.isfile(alt):
                        raise OptionsFileError(f"-options_file: cannot read '{inc}' (included from "
                                              f"'{path}'); accepted: an existing, readable PETSc options file")
                    inc = alt
                tokens += _expand_file(inc, seen | {real})
            elif parts[0] in FILE_OPTIONS and len(parts) == 2:
                tokens += [parts[0], _resolve_beside(parts[1].strip(), path)]
            else:
                tokens += parts
    return tokens


def expand_options_files(argv):
    out = [argv[0]] if argv else []
    i = 1
    while i < len(argv):
        if argv[i] == "-options_file":
            if i + 1 >= len(argv):
                raise OptionsFileError("-options_file: a file name is required")
            f = argv[i + 1]
            if not os.path.isfile(f) or not os.access(f, os.R_OK):
                raise OptionsFileError(f"-options_file: cannot read '{f}'; accepted: an existing, "
                                      "readable PETSc options file")
            out += _expand_file(f, frozenset())
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def is_key(token):
    """PETSc's rule for an option name (see the module docstring)."""
    if not token.startswith("-") or len(token) < 2:
        return False
    rest = token[2:] if token.startswith("--") else token[1:]
    if not rest[:1].isalpha():
        return False            # -1, -1,-1, -0.5, -.5
    head = token.split(",")[0]
    try:
        float(head)
        return False            # -inf, -infinity, -nan
    except ValueError:
        return True


def option_pairs(tokens, expand=True, flag=""):
    """[(name without '-', value, or `flag` for an option without one)] of argv-like
    tokens (options files expanded unless expand=False).  InputError for a token
    that is neither a name nor a name's value."""
    if expand:
        tokens = expand_options_files([""] + list(tokens))[1:]
    pairs = []
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        if not is_key(tok):
            raise InputError(f"'{tok}' is not an option name (options start with '-')")
        if i + 1 < len(tokens) and not is_key(tokens[i + 1]):
            pairs.append((tok.lstrip("-"), tokens[i + 1]))
            i += 2
        else:
            pairs.append((tok.lstrip("-"), flag))
            i += 1
    return pairs
