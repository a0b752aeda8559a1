"""Deployment: the command line, router, launcher, supervisor, scenarios and settings,
secure mode, experiments, reports, plots and monitors."""
