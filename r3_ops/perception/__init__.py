"""Point clouds to object lists: ground removal, clustering, GJK hull merge, box fit, detection, detection quality."""
