"""MkDocs hooks: the README is the site's home page, and experiments/results/ (its write-ups,
tables and figures) is part of the site, so that the links the pages write for the repository
(`../experiments/results/...`, from the README `experiments/results/...`) work in both."""

from __future__ import annotations

import os
import re

from mkdocs.structure.files import File

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join("experiments", "results")


def on_files(files, config):
    readme = open(os.path.join(REPO, "README.md")).read()
    files.append(File.generated(config, "index.md", content=re.sub(r"\]\(docs/", "](", readme)))
    for root, _, names in os.walk(os.path.join(REPO, RESULTS)):
        for name in names:
            path = os.path.join(root, name)
            files.append(File.generated(config, os.path.relpath(path, REPO).replace(os.sep, "/"),
                                        abs_src_path=path))
    return files


def on_page_markdown(markdown, page, config, files):
    # A page in docs/ links to ../experiments/results/...: in the site that is experiments/results/.
    return re.sub(r"\]\(\.\./experiments/", "](experiments/", markdown)
