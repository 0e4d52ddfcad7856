"""Recordings: the recorder (it runs onboard), replay of logs and recordings, recovery of cut files."""
