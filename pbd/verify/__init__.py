"""Closed-loop execution in simulation (``pbd verify``): the arm's motion run through the
quasi-static contact model against the holder as it really is; whether the spindle seats, how
hard it pushes, whether it jams, and how that holds under holder placement error
(:mod:`pbd.verify.trial`, :mod:`pbd.verify.motions`, :mod:`pbd.verify.campaign`)."""
