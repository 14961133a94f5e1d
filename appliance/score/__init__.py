"""Scoring training sessions from the tracked poses: the bean-drop task's events (events.py),
motion metrics of the tool tips (motion.py), a session and the pipeline's handle on it
(session.py), the summary files and plot for the instructor (report.py). docs/scoring.md
has the definitions and their sources."""
