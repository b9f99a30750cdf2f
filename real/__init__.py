"""Real driving data: the readers that turn real logs (NAVSIM OpenScene, Argoverse 2, nuScenes via ScenarioNet, the
NAVSIM bridge's exports) into data.Scene (logs.py: the sources and their caches, on the readers openscene.py, av2.py,
nuscenes.py and what they share, scene.py), and the bridge that runs inside NAVSIM v1.1's own environment
(navsim_bridge.py, `python -m real.navsim_bridge`). Nothing here is imported by a stage that does not read real data.
"""
