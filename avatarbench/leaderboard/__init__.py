"""Results store, table specs, the report every reader of results shares (tables, ranking,
notes), plots and the static leaderboard."""
