"""The language's built-in vocabulary: its keywords, types, declaration attributes and
functions with their arities (the parser refuses keywords as names, the elaborator checks
calls against these; the highlighter and the language server list them)."""

import difflib

KEYWORDS = (
    "model record connector package study type end within import extends parameter constant "
    "input output replaceable constrainedby redeclare partial flow equation initial connect if "
    "then elseif else and or not true false sweep in objective sustain for loop function "
    "algorithm assert"
).split()


BUILTIN_TYPES = ("Real", "Integer", "Boolean", "String")
ATTRIBUTES = ("start", "min", "max", "unit", "fixed", "nominal")
FUNCTIONS_SAME_DIMS = ("abs", "min", "max", "ceil", "floor")
FUNCTIONS_DIMENSIONLESS = ("exp", "log", "log10", "sin", "cos", "tan", "asin", "acos", "atan",
                           "sinh", "cosh", "tanh", "asinh")
FUNCTIONS_ARRAY = ("sum", "size", "zeros", "ones", "fill")
FUNCTIONS = ("der", "sqrt", "sign", *FUNCTIONS_SAME_DIMS, *FUNCTIONS_DIMENSIONLESS,
             *FUNCTIONS_ARRAY)
# min/max of one argument: the least/greatest element of an array
ARITY = {"der": (1, 1), "min": (1, 2), "max": (1, 2), "size": (1, 2), "zeros": (1, 2),
         "ones": (1, 2), "fill": (2, 3)}


def keyword_hint(word: str) -> str:
    """"'equaton' is not a keyword: did you mean 'equation'?" for a near-miss, else ''."""
    if word in KEYWORDS:
        return ""
    close = difflib.get_close_matches(word, KEYWORDS, n=1, cutoff=0.65)
    return f"'{word}' is not a keyword: did you mean '{close[0]}'?" if close else ""
