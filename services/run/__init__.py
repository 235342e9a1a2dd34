"""The run application: config and presets, the run state and its loops (sync, async, single-policy), run
sessions, compare, profile, playback."""
