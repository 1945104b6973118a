"""StereoTwin service: HTTP API, settings, database schema and job queue."""
