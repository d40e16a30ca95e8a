"""Infrastructure shared by the OnePose services: object storage, caches, job queue."""
