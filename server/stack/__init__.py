"""The embedded default stack (`dmp-coach up`): router, service, sims, API, Meshcat in one command."""
