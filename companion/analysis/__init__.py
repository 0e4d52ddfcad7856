"""Offline analysis: experiments, validations on real data, replay figures, the real data's lookup, the demo."""
