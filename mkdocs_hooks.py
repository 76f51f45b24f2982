"""MkDocs hooks: the docstrings' Sphinx roles (:func:`~ehs_jax.simulate`) as plain code spans in the API reference."""

import re

# mkdocstrings renders :func:`~ehs_jax.simulate` as ":func:<code>~ehs_jax.simulate</code>"; the tilde, as in
# Sphinx, keeps only the last component of the name
_ROLE = re.compile(r":(?:func|class|data|attr|meth|mod|obj|exc):<code>(~?)([^<]*)</code>")


def on_page_content(html, page, config, files):
    return _ROLE.sub(lambda m: f"<code>{m[2].rsplit('.', 1)[-1] if m[1] else m[2]}</code>", html)
