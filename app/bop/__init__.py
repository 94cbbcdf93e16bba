"""The BOP dataset layout: readers and writers in one place (`io`), the dataset view, results CSV."""

from app.bop.dataset import BopDataset, GtInstance, Target
from app.bop.results_csv import ResultRow, load_results_csv, save_results_csv

__all__ = ["BopDataset", "GtInstance", "ResultRow", "Target", "load_results_csv", "save_results_csv"]
