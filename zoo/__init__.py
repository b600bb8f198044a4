"""The recipes (YAML), installed as the data package ``sb3_crowdswitch.zoo_recipes``: no code lives here.

A regular package (not a namespace one), so that ``importlib.resources.files`` gives a plain folder.
"""
