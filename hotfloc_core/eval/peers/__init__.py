"""Peer baselines evaluated side by side with HOTFLoc++ (`hotfloc evaluate --peers`).

- ``scan_context``: Scan Context descriptors + ring-key search (numpy), FPFH+RANSAC on its top-1.
- ``fpfh_ransac``: our retrieval + MSGV ranking, open3d FPFH+RANSAC on the same pairs.
- ``kiss_matcher``: our retrieval and ranking, KISS-Matcher registration of the same pairs.
- ``bbs``: hdl_global_localization's branch-and-bound scan matching of a trunk slice against
  the whole map's 2D grid, lifted to 6-DoF by ICP (no retrieval; ~5-15 s per query in numpy,
  so ``--peers all`` leaves it out: name it).
"""

PEER_NAMES = ('scan_context', 'fpfh_ransac', 'kiss_matcher', 'bbs')
# ``--peers all``: the peers cheap enough for every benchmark run
ALL_PEERS = ('scan_context', 'fpfh_ransac', 'kiss_matcher')
