"""The browser studio (viser): live sensor, stage 3D, jog, goals, jobs, review.

One module per panel, sharing state only through :class:`~tactile_studio.studio.state.StudioState`:

- ``app.py``      builds the server and the panels, runs the render thread, checks host and port
- ``origin.py``   only the studio's own page may connect (the Origin check in front of viser); no share links
- ``state.py``    the shared state: the rig (open, lent or faulted), the hardware lock, the motion worker,
                  events, notifications
- ``motion.py``   the motion worker (a mixin of the state: stage commands queued, run off the GUI threads),
                  the hardware lock, continuous jogs with their deadman
- ``workspace.py`` reads the workspace defensively: a bad run, model, dataset or goal file is skipped, named
- ``live.py``     the live sensor frame, the model image, contact level, difference view + centroid
- ``stage3d.py``  the CNC stage and the task's object in the 3D scene, the travel box, a drag gizmo,
                  "Pause 3D view" (hides the scene and stops its updates, for browsers without a GPU)
- ``jog.py``      STOP / Unlock, jog buttons and step sizes, go-to, home, position readout
- ``goals.py``    the goals panel (capture, gallery, rename, delete, upload) over ``control/goals.py``'s store
- ``job_runner.py`` the job runner (one job at a time, in a worker thread; its states)
- ``jobs.py``     the jobs panel (collect, train, MPC, film strip)
- ``job_defs.py`` one function per job (collection, training, MPC, the centroid baseline), each calling
                  the function the CLI calls
- ``curves.py``   the live plots as pictures: loss on a log axis, cost per step; computed, distinct tick labels
- ``liveimage.py`` a picture replaced many times a second (an HTML ``<img>``), for the live sensor frames
- ``review.py``   past runs and dataset episodes, browsed as film strips
- ``recordings.py`` what the review panel lists and draws (datasets, runs, models), without widgets
- ``strips.py``   film-strip images (goal | current | predicted) as uint8 arrays

Nothing outside this package imports it except the CLI command that starts it.
"""
