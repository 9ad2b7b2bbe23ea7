"""mkdocs hooks (mkdocs.yml): the README as the site's home page, and links that hold on the site.

The pages are written for the repository's own file view, where README.md is at the top and links
reach any file. On the site the pages are docs/ alone, so:
- README.md becomes index.md (its links into docs/ lose that prefix);
- every relative link is resolved from the page's place in the repository: into docs/, it points at
  the same page or file on the site; at README.md, at index.md; at a file outside docs/ (a script,
  requirements.txt) or at a folder, it becomes its text: the site has no such file, the repository view keeps it.
"""

import posixpath
import re
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"(!?)\[((?:[^\[\]]|\[[^\]]*\])*)\]\(([^)\s]+)\)")
EXTERNAL = re.compile(r"^(?:[a-z][a-z0-9+.-]*:|#|/)", re.I)  # http:, mailto:, an anchor, an absolute path


def site_target(target: str, source: str, page: str):
    """The link `target` of the page whose repository file is `source` (README.md, docs/x/y.md), as the
    site page `page` (index.md, x/y.md) must write it; None where the site has no such file."""
    path, hash_, anchor = target.partition("#")
    resolved = posixpath.normpath(posixpath.join(posixpath.dirname(source), path))
    if resolved == "README.md":
        inside = "index.md"
    elif resolved.startswith("docs/") and not (ROOT / resolved).is_dir():  # a folder is no page of the site
        inside = resolved[len("docs/"):]
    else:
        return None
    return posixpath.relpath(inside, posixpath.dirname(page) or ".") + hash_ + anchor


def rewrite_links(markdown: str, source: str, page: str) -> str:
    def one(match):
        bang, text, target = match.groups()
        if EXTERNAL.match(target):
            return match.group(0)
        new = site_target(target, source, page)
        if new is None:
            return text if not bang else ""
        return f"{bang}[{text}]({new})"

    return LINK.sub(one, markdown)


def on_files(files, config):
    readme = (ROOT / "README.md").read_text()
    files.append(File.generated(config, "index.md", content=rewrite_links(readme, "README.md", "index.md")))
    return files


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri == "index.md":  # made from the README above, its links already the site's
        return markdown
    return rewrite_links(markdown, "docs/" + page.file.src_uri, page.file.src_uri)
