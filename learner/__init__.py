"""The GAC learner: networks, data organizer, TD3 / SAC / DroQ updates, PG variation."""
