"""End-to-end tests: the real server, worker and simulated bridge, driven through the API."""
