"""The scorer's NAVSIM internals, each a piece of NAVSIM v1.1 / v2 that scorer.py calls: the re-simulation of a plan
(simulation.py), the exact geometric predicates on every candidate's boxes (geometry.py) and the comfort metrics
(comfort.py). A reader of the paper needs none of them; a reader of the PDM score starts at scorer.py."""
