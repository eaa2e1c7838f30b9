"""localcal application: plans, campaigns, session files and the command line."""
