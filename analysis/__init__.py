"""What `python evaluate.py` reads out beyond the tables: why the planner picks what it picks (diagnosis.py, for
`--diagnose`) and the figures it draws (figures.py)."""
