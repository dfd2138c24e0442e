"""Stage 2, the dynamics: cantilever modes, Fourier wind, the exact oscillator recurrence on the
device, the periodic solution and the gains that calibrate each skeleton (docs/METHOD.md sections 2-5)."""
