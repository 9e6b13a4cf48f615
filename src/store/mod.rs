//! SQLite through sqlx: runs, their events and their stored pictures.
