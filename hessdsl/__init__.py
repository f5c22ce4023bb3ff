"""hessdsl: a DSL and solver for hybrid energy storage systems of electric vehicles."""

__version__ = "0.1.0"
