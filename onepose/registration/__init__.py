"""Registration: scans without a box or without poses made into posed scans in the object's own frame."""
