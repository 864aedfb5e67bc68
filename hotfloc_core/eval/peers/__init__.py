"""Peer baselines evaluated side by side with HOTFLoc++ (`hotfloc evaluate --peers`).

- ``scan_context``: Scan Context descriptors + ring-key search (numpy), FPFH+RANSAC on its top-1.
- ``fpfh_ransac``: our retrieval + MSGV ranking, open3d FPFH+RANSAC on the same pairs.
- ``kiss_matcher``: our retrieval and ranking, KISS-Matcher registration of the same pairs.
"""

PEER_NAMES = ('scan_context', 'fpfh_ransac', 'kiss_matcher')
