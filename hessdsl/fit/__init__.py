"""`hess fit`: cell parameters identified from data (docs/fit.md).

data.py reads the data sets (the strict reader of hessdsl/csvtable.py), law.py compiles the
cell's own equations and simulates them, lsq.py is the least-squares core with its
diagnostics, cell.py runs a fit, residuals.py compares it with the data and judgement.py
says whether it is a model, writer.py writes the fitted cell through the
syntax tree and the printer, report.py and plot.py show the result.
"""

from hessdsl.fit.cell import CellFit, fit_cell
from hessdsl.fit.data import FitData, read_fit_data
from hessdsl.fit.report import report
from hessdsl.fit.writer import package_of

__all__ = ["CellFit", "FitData", "fit_cell", "package_of", "read_fit_data", "report"]
