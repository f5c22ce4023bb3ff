"""The language's built-in vocabulary: the attributes of a declaration and the built-in
functions with their arities (the elaborator checks calls against these; the highlighter and
the language server list them)."""

ATTRIBUTES = ("start", "min", "max", "unit", "fixed", "nominal")
FUNCTIONS_SAME_DIMS = ("abs", "min", "max", "ceil", "floor")
FUNCTIONS_DIMENSIONLESS = ("exp", "log", "log10", "sin", "cos", "tan", "asin", "acos", "atan",
                           "sinh", "cosh", "tanh")
FUNCTIONS_ARRAY = ("sum", "size", "zeros", "ones", "fill")
FUNCTIONS = ("der", "sqrt", "sign", *FUNCTIONS_SAME_DIMS, *FUNCTIONS_DIMENSIONLESS,
             *FUNCTIONS_ARRAY)
# min/max of one argument: the least/greatest element of an array
ARITY = {"der": (1, 1), "min": (1, 2), "max": (1, 2), "size": (1, 2), "zeros": (1, 2),
         "ones": (1, 2), "fill": (2, 3)}
