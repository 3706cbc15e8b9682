"""Sphinx configuration: MyST pages (the guide), autodoc with napoleon (the API reference, from the docstrings'
Google sections and Sphinx roles), the command line reference generated from the argparse parsers.

Build: ``python -m sphinx -W -b html docs OUT`` (warnings are errors).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent / "_ext"))

project = "softshape-jax"
author = "softshape-jax contributors"
copyright = "softshape-jax contributors, MIT licence"
extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.viewcode", "cli_reference"]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "_ext"]
html_theme = "furo"
html_title = "softshape-jax"
myst_heading_anchors = 3
myst_enable_extensions = ["dollarmath"]
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # (the signatures carry them; the docstrings say the shapes)
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": False}
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
napoleon_use_ivar = True  # (an "Attributes:" section as a field list: autodoc documents the fields themselves)
# The Basic section's entries repeat the stages' (not indexed there), so a field name they share with a sibling
# class (``width`` of every camera) has several targets: such ambiguities are not errors.
suppress_warnings = ["ref.python"]
