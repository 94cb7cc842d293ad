"""teleassist.viz: what a user sees of a run.

``replay``: a self-contained static HTML replay (meshcat, no server) and an opt-in live view.
``plots``: matplotlib figures (headless) of demonstrations, plans, stiffness, authority and valve.
``demo``: a made-up run to try both without a controller.
"""
