"""The study's one time base. Logged poses, windows, plans, the world's steps and the tracker's all run on
the same 0.1 s clock (Alpamayo-R1's: 16 history poses, 64 future poses at 10 Hz)."""

DT = 0.1  # s between poses
RATE_HZ = 10.0  # poses per second, 1 / DT
N_HISTORY = 16  # poses t0-1.5 s .. t0
N_FUTURE = 64  # poses t0+0.1 s .. t0+6.4 s
