"""mkdocs hooks (`mkdocs.yml`): the site shows the repository's `README.md` as its home page
and `benchmarks/README.md`, `benchmarks/RESULTS.md`, `calibration/README.md` and
`designs/README.md` as pages, so that each is written once, where it is read on GitHub.
Links are written as repository paths (`docs/model.md` from the README,
`../calibration/README.md` from `docs/`); here they become site paths. A link to any other
file outside `docs/` is left as it is, and `mkdocs build --strict` fails on it."""

import pathlib
import posixpath
import re

from mkdocs.structure.files import File

ROOT = pathlib.Path(__file__).resolve().parents[1]

#: Repository file -> its page on the site.
INCLUDED = {
    "README.md": "index.md",
    "benchmarks/README.md": "benchmarks/scripts.md",
    "benchmarks/RESULTS.md": "benchmarks/results.md",
    "calibration/README.md": "calibration/studies.md",
    "designs/README.md": "designs/studies.md",
}
_PAGE_TO_REPO = {page: repo for repo, page in INCLUDED.items()}

# A markdown link or image target: ](target) or ](target "title"), not a URL or an anchor.
_LINK = re.compile(r"\]\((?![a-z][a-z0-9+.-]*:|#)([^)\s]+)")


def on_files(files, config):
    for repo, page in INCLUDED.items():
        files.append(File.generated(config, page, abs_src_path=str(ROOT / repo)))
    return files


def _site_path(repo_path: str) -> str | None:
    if repo_path in INCLUDED:
        return INCLUDED[repo_path]
    if repo_path.startswith("docs/"):
        return repo_path.removeprefix("docs/")
    return None


def on_page_markdown(markdown, page, config, files):
    page_uri = page.file.src_uri
    repo_dir = posixpath.dirname(_PAGE_TO_REPO.get(page_uri, "docs/" + page_uri))
    site_dir = posixpath.dirname(page_uri) or "."

    def rewrite(match: re.Match) -> str:
        target, hash_, anchor = match.group(1).partition("#")
        if not target:
            return match.group(0)
        site = _site_path(posixpath.normpath(posixpath.join(repo_dir, target)))
        if site is None:
            return match.group(0)
        return "](" + posixpath.relpath(site, site_dir) + hash_ + anchor

    return _LINK.sub(rewrite, markdown)
