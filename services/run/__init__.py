"""The run application: the run state and its loops (sync, async, single-policy), run
sessions, compare, profile, playback."""
