"""The Evaluation view: run or open an evaluation (and a robustness sweep), its tables and analysis."""
