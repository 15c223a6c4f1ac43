"""MkDocs hook: the reference pages and the performance page, generated from the code at build.

Each page is made from what the program itself holds, so it cannot drift from it:

- ``reference/cli.md`` from ``labd.cli.build_parser()`` (every sub-command and flag);
- ``reference/http-api.md`` from the OpenAPI schema the FastAPI app serves, and the app's
  WebSocket routes;
- ``reference/profiles.md`` and ``reference/scenarios.md`` from the pydantic models;
- ``explanation/performance.md`` (and its plots) from ``benchmarks/results/*.json``.

The functions are importable without MkDocs (``tests/docs`` checks their output).
"""

from __future__ import annotations

import argparse
import ast
import io
import json
import math
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

REPOSITORY = Path(__file__).resolve().parents[2]
RESULTS_DIR = REPOSITORY / "benchmarks" / "results"
DOCS_DIR = REPOSITORY / "docs"
#: Files of the repository outside docs/ that the site shows as pages: a link to one of them,
#: from any page, leads to its page.
REPOSITORY_PAGES = {"firmware/README.md": "reference/firmware.md"}
_LINK = re.compile(r"\]\((?P<target>[^)\s#]+\.md)(?P<anchor>#[^)\s]*)?\)")


def _cell(text: object) -> str:
    """Markdown table cell: one line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


# -- the command line ------------------------------------------------------------------------


def _subcommands(parser: argparse.ArgumentParser) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield from action.choices.items()


def _flag_rows(parser: argparse.ArgumentParser) -> list[str]:
    rows = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
            continue
        if action.option_strings:
            name = ", ".join(f"`{flag}`" for flag in action.option_strings)
            if action.nargs != 0:
                metavar = action.metavar or action.dest.upper()
                name += f" `{' '.join(metavar) if isinstance(metavar, tuple) else metavar}`"
        else:
            name = f"`{action.metavar or action.dest}`"
        default = action.default
        shown = ("" if default in (None, False, argparse.SUPPRESS) or action.nargs == 0
                 else f"`{default}`")
        rows.append(f"| {name} | {_cell(action.help or '')} | {shown} |")
    return rows


def cli_reference() -> str:
    """Every ``labd`` sub-command with its usage and every flag, from the argparse parsers."""
    from labd.cli import build_parser

    parser = build_parser()
    out = ["# Command line", "",
           "Generated from `labd.cli.build_parser()` when the docs are built: every sub-command "
           "and flag of the installed `labd`. `labd COMMAND --help` prints the same.", "",
           "```text", parser.format_usage().strip(), "```", "",
           "| flag | meaning | default |", "|---|---|---|", *_flag_rows(parser), ""]
    for name, sub in _subcommands(parser):
        out += [f"## labd {name}", ""]
        if sub.description:
            out += [sub.description.strip(), ""]
        out += ["```text", sub.format_usage().strip(), "```", ""]
        rows = _flag_rows(sub)
        if rows:
            out += ["| argument | meaning | default |", "|---|---|---|", *rows, ""]
    return "\n".join(out)


# -- the HTTP API ----------------------------------------------------------------------------


def docs_app() -> Any:
    """The FastAPI app whose schema the reference shows: the sim profile's, never started.

    The one place that calls ``create_app``: building the app opens nothing (the lifespan
    does, and it does not run here).
    """
    from labd.daemon import Settings
    from labd.daemon.api import ControlLink, create_app
    from labd.daemon.channel import control_socket_path

    settings = Settings(token="docs")
    return create_app(settings, ControlLink(control_socket_path(settings.data_dir)))


def _schema_name(schema: dict[str, Any]) -> str:
    if "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        return f"[{name}](#{name.lower()})"
    if "anyOf" in schema:
        return " or ".join(_schema_name(s) for s in schema["anyOf"])
    if schema.get("type") == "array":
        return f"array of {_schema_name(schema.get('items', {}))}"
    if "enum" in schema:
        return " \\| ".join(f"`{json.dumps(v)}`" for v in schema["enum"])
    if "const" in schema:
        return f"`{json.dumps(schema['const'])}`"
    return str(schema.get("type", "any"))


def http_reference() -> str:
    """Every REST route from the app's OpenAPI schema, its WebSocket routes, the schemas."""
    from starlette.routing import WebSocketRoute

    app = docs_app()
    schema = app.openapi()
    out = ["# REST and WebSocket API", "",
           f"Generated from the OpenAPI schema the daemon serves (`/openapi.json`, "
           f"{schema['info']['title']} {schema['info']['version']}) when the docs are built. "
           "The conventions (tokens, errors, limits, the e-stop port) are in "
           "[API conventions and limits](../api.md); a running daemon serves the same schema "
           "interactively at `/docs`.", "",
           "| method | path | what it does |", "|---|---|---|"]
    operations = []
    for path, methods in schema["paths"].items():
        for method, operation in methods.items():
            operations.append((path, method.upper(), operation))
            anchor = f"{method}-{path}".lower()
            anchor = "".join(c if c.isalnum() else "-" for c in anchor).strip("-")
            out.append(f"| {method.upper()} | [`{path}`](#{anchor}) | "
                       f"{_cell(operation.get('summary', ''))} |")
    from labd.daemon.api import served_routes

    websockets = [r for r in served_routes(app) if isinstance(r, WebSocketRoute)]
    for route in websockets:
        anchor = f"websocket-{route.path.strip('/').replace('/', '-')}"
        summary = ((route.endpoint.__doc__ or "").strip().splitlines() or [""])[0]
        out.append(f"| WebSocket | [`{route.path}`](#{anchor}) | {_cell(summary)} |")
    out.append("")
    for path, method, operation in operations:
        anchor = "".join(c if c.isalnum() else "-" for c in f"{method}-{path}".lower()).strip("-")
        out += [f"## {method} `{path}` {{#{anchor}}}", ""]
        if operation.get("description"):
            out += [operation["description"].strip(), ""]
        security = "needs the bearer token" if operation.get("security") else "no token"
        out += [f"Authorisation: {security}.", ""]
        parameters = operation.get("parameters", [])
        if parameters:
            out += ["| parameter | in | type | required |", "|---|---|---|---|"]
            out += [f"| `{p['name']}` | {p['in']} | {_schema_name(p.get('schema', {}))} | "
                    f"{'yes' if p.get('required') else 'no'} |" for p in parameters]
            out.append("")
        body = operation.get("requestBody", {}).get("content", {})
        for media, content in body.items():
            out += [f"Body ({media}): {_schema_name(content.get('schema', {}))}.", ""]
        responses = operation.get("responses", {})
        if responses:
            out += ["| status | meaning |", "|---|---|"]
            out += [f"| {code} | {_cell(r.get('description', ''))} |"
                    for code, r in responses.items()]
            out.append("")
    for route in websockets:
        anchor = f"websocket-{route.path.strip('/').replace('/', '-')}"
        out += [f"## WebSocket `{route.path}` {{#{anchor}}}", "",
                (route.endpoint.__doc__ or "").strip() or "(no description)", ""]
    components = schema.get("components", {}).get("schemas", {})
    if components:
        out += ["## Schemas", ""]
    for name, component in components.items():
        out += [f"### {name} {{#{name.lower()}}}", ""]
        if component.get("description"):
            out += [" ".join(component["description"].split()), ""]
        properties = component.get("properties", {})
        required = set(component.get("required", []))
        if properties:
            out += ["| field | type | required | default |", "|---|---|---|---|"]
            for field, spec in properties.items():
                default = f"`{json.dumps(spec['default'])}`" if "default" in spec else ""
                out.append(f"| `{field}` | {_schema_name(spec)} | "
                           f"{'yes' if field in required else 'no'} | {_cell(default)} |")
            out.append("")
    return "\n".join(out)


# -- profiles and scenario files -------------------------------------------------------------

_BOUNDS = (("minimum", ">="), ("exclusiveMinimum", ">"), ("maximum", "<="),
           ("exclusiveMaximum", "<"), ("minItems", "items >="), ("maxItems", "items <="))


def _field_type(spec: dict[str, Any], defs: dict[str, Any]) -> str:
    if "$ref" in spec:
        return f"table `{spec['$ref'].rsplit('/', 1)[-1]}`"
    if "anyOf" in spec:
        return " or ".join(_field_type(s, defs) for s in spec["anyOf"])
    if "enum" in spec:
        return " \\| ".join(f"`{json.dumps(v)}`" for v in spec["enum"])
    if "const" in spec:
        return f"`{json.dumps(spec['const'])}`"
    kind = spec.get("type", "any")
    if kind == "array":
        kind = f"list of {_field_type(spec.get('items', {}), defs)}"
    bounds = [f"{sign} {spec[key]}" for key, sign in _BOUNDS if key in spec]
    return kind + (f" ({', '.join(bounds)})" if bounds else "")


def _table_rows(prefix: str, model: dict[str, Any], defs: dict[str, Any],
                tables: list[tuple[str, dict[str, Any]]]) -> list[str]:
    rows = []
    required = set(model.get("required", []))
    for field, spec in model.get("properties", {}).items():
        key = f"{prefix}{field}"
        variants = [spec, *spec.get("anyOf", [])]
        refs = [s["$ref"] for s in variants if "$ref" in s]
        items = [item["$ref"] for s in variants if s.get("type") == "array"
                 for item in [s.get("items", {}), *s.get("prefixItems", [])] if "$ref" in item]
        if refs:  # a sub-table: listed with its own heading
            tables.append((key, defs[refs[0].rsplit("/", 1)[-1]]))
        elif items:  # a list of tables: its entries' keys go by their index, as errors say
            tables.append((f"{key}.N", defs[items[0].rsplit("/", 1)[-1]]))
        default = ("required" if field in required
                   else f"`{json.dumps(spec['default'])}`" if "default" in spec else "")
        rows.append(f"| `{key}` | {_field_type(spec, defs)} | {_cell(default)} |")
    return rows


def model_reference(model: type[Any], title: str, intro: str) -> str:
    """Every key of a TOML file validated by ``model``, table by table, from its JSON schema."""
    schema = model.model_json_schema()
    defs = schema.get("$defs", {})
    out = [f"# {title}", "", intro, ""]
    tables: list[tuple[str, dict[str, Any]]] = [("", schema)]
    seen = 0
    while seen < len(tables):
        key, table = tables[seen]
        seen += 1
        if not key:
            heading = "Top level"
        elif key.endswith(".N"):
            heading = f"`[[{key.removesuffix('.N')}]]`: a list, entry N (from 0)"
        else:
            heading = f"`[{key}]`"
        out += [f"## {heading}", ""]
        if table.get("description"):
            out += [table["description"].strip(), ""]
        out += ["| key | type | default |", "|---|---|---|",
                *_table_rows(f"{key}." if key else "", table, defs, tables), ""]
    return "\n".join(out)


def profiles_reference() -> str:
    """The hardware-profile schema (``labd.profiles.Profile``)."""
    from labd.profiles import Profile, available_profiles

    names = ", ".join(f"`{name}`" for name in available_profiles())
    return model_reference(
        Profile, "Hardware profiles",
        "Generated from the pydantic models of `labd.profiles` when the docs are built. A "
        "profile is a TOML file (`labd serve --profile NAME|PATH`; shipped: "
        f"{names}). Unknown keys, wrong types and values out of range are refused at start "
        "with the file and the dotted key named.")


def scenarios_reference() -> str:
    """The scenario-file schema (``labd.scenarios.Scenario``)."""
    from labd.scenarios import Scenario

    return model_reference(
        Scenario, "Scenario files",
        "Generated from the pydantic models of `labd.scenarios` when the docs are built. A "
        "scenario file is what `labd simulate`, `labd reproduce` and `labd sweep` read; "
        "[Write a scenario file](../how-to/scenario-file.md) walks through one. Gains go by "
        "the paper's names; a gain of another law, an unknown key or a non-finite number is "
        "refused with the file and the dotted key named.")


# -- the performance page --------------------------------------------------------------------


def load_results(results_dir: Path = RESULTS_DIR) -> list[dict[str, Any]]:
    """Every result file, by benchmark name."""
    return [json.loads(p.read_text()) for p in sorted(results_dir.glob("*.json"))]


def _benchmark_summary(command: str) -> str:
    """The first line of the benchmark script's docstring."""
    for word in command.split():
        if word.startswith("benchmarks/") and word.endswith(".py"):
            path = REPOSITORY / word
            if path.exists():
                doc = ast.get_docstring(ast.parse(path.read_text())) or ""
                return doc.strip().splitlines()[0] if doc.strip() else ""
    return ""


def _number(value: Any) -> str:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return _cell(value)
    if isinstance(value, int):
        return str(value)
    if value == 0 or not math.isfinite(value):
        return str(value)
    return f"{value:.4g}"


def _plot(name: str, series: dict[str, dict[str, list[float]]]) -> bytes | None:
    """One PNG for a result's series: lines over ``t_s``, else the spread of each sample."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = {k: g for k, g in series.items() if g and any(len(v) for v in g.values())}
    if not groups:
        return None
    figure, axes = plt.subplots(1, len(groups), figsize=(6.4 * len(groups), 3.6), squeeze=False)
    for axis, (quantity, group) in zip(axes[0], groups.items(), strict=True):
        if "t_s" in group:
            for label, values in group.items():
                if label != "t_s":
                    axis.plot(group["t_s"], values, marker="o", label=label)
            axis.set_xlabel("t [s]")
            axis.legend()
        else:
            labels = [label for label, values in group.items() if values]
            axis.boxplot([group[label] for label in labels], orientation="horizontal")
            axis.set_yticks(range(1, len(labels) + 1), labels)
            axis.set_xlabel(quantity)
        axis.set_title(quantity)
        axis.grid(alpha=0.3)
    figure.suptitle(name)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=90, metadata={"Software": None})
    plt.close(figure)
    return buffer.getvalue()


def performance_page(results_dir: Path = RESULTS_DIR) -> tuple[str, dict[str, bytes]]:
    """The performance page and its plots (file name -> PNG), from the result files."""
    results = load_results(results_dir)
    out = ["# Performance", "",
           "Generated from `benchmarks/results/*.json` when the docs are built. Each benchmark "
           "in `benchmarks/` is run by hand and writes its own result file (the command, the "
           "machine, its load average before and after, and the figures), so rerunning one "
           "and rebuilding the docs updates this page. Read the figures with the load beside "
           "them: a machine shared with other work slows everything, ratios less than times.",
           "", "| benchmark | what it measures | load (1 min) before, after |", "|---|---|---|"]
    for result in results:
        out.append(f"| [{result['benchmark']}](#{result['benchmark'].replace('_', '-')}) | "
                   f"{_cell(_benchmark_summary(result['command']))} | "
                   f"{result['load_before'][0]}, {result['load_after'][0]} |")
    out.append("")
    measured = {word for result in results for word in result["command"].split()}
    unmeasured = sorted(p.name for p in (REPOSITORY / "benchmarks").glob("[!_]*.py")
                        if f"benchmarks/{p.name}" not in measured
                        and "Result(" in p.read_text())
    if unmeasured:
        out += ["Benchmarks with no result file yet (run by hand, they write one): "
                + ", ".join(f"`benchmarks/{name}`" for name in unmeasured) + ".", ""]
    plots: dict[str, bytes] = {}
    for result in results:
        name = result["benchmark"]
        machine = result["machine"]
        out += [f"## {name} {{#{name.replace('_', '-')}}}", "",
                _benchmark_summary(result["command"]), "",
                "```sh", result["command"], "```", "",
                f"Machine: {machine.get('cpus_usable') or machine.get('cpus')} usable CPUs "
                f"({_cell(machine.get('cpu_model') or 'unknown model')}), "
                f"{machine.get('memory_gib')} GiB, {machine.get('system')}, Python "
                f"{machine.get('python')}. Load average (1, 5, 15 min): "
                f"{', '.join(map(str, result['load_before']))} before, "
                f"{', '.join(map(str, result['load_after']))} after; "
                f"the run took {result['duration_s']} s"
                + (f" at commit `{result['git_commit']}`." if result.get("git_commit") else "."),
                ""]
        png = _plot(name, result.get("series") or {})
        if png is not None:
            file_name = f"performance-{name}.png"
            plots[file_name] = png
            out += [f"![{name}]({file_name})", ""]
        out += ["| figure | value |", "|---|---|"]
        out += [f"| `{key}` | {_number(value)} |" for key, value in result["figures"].items()]
        out.append("")
        if result.get("notes"):
            out += [result["notes"], ""]
    return "\n".join(out), plots


# -- pages from elsewhere in the repository --------------------------------------------------


def rehome_links(markdown: str, original: Path, page_uri: str) -> str:
    """Links written relative to ``original`` (any file of the repository), for ``page_uri``.

    A link into docs/, or to a file of ``REPOSITORY_PAGES``, is made relative to the site page;
    links to anything else are left as they are (the strict build then names them).
    """
    page_dir = (DOCS_DIR / page_uri).parent

    def fix(match: re.Match[str]) -> str:
        target = match["target"]
        if "://" in target:
            return match[0]
        resolved = Path(os.path.normpath(original.parent / target))
        try:
            inside = resolved.relative_to(DOCS_DIR)
        except ValueError:
            try:
                mapped = REPOSITORY_PAGES.get(resolved.relative_to(REPOSITORY).as_posix())
            except ValueError:
                return match[0]
            if mapped is None:
                return match[0]
            inside = Path(mapped)
        new = os.path.relpath(DOCS_DIR / inside, page_dir)
        return f"]({Path(new).as_posix()}{match['anchor'] or ''})"

    return _LINK.sub(fix, markdown)


def repository_pages() -> dict[str, str]:
    """The pages made from files outside docs/ (``REPOSITORY_PAGES``), links rehomed."""
    return {uri: rehome_links((REPOSITORY / source).read_text(), REPOSITORY / source, uri)
            for source, uri in REPOSITORY_PAGES.items()}


# -- the MkDocs hook -------------------------------------------------------------------------


def generated_pages() -> dict[str, str | bytes]:
    """Every generated file of the site, by its path under docs/."""
    pages: dict[str, str | bytes] = {
        "reference/cli.md": cli_reference(),
        "reference/http-api.md": http_reference(),
        "reference/profiles.md": profiles_reference(),
        "reference/scenarios.md": scenarios_reference(),
        **repository_pages(),
    }
    text, plots = performance_page()
    pages["explanation/performance.md"] = text
    pages.update({f"explanation/{name}": png for name, png in plots.items()})
    return pages


def on_files(files: Any, config: Any) -> Any:
    """Add the generated pages to the site (MkDocs >= 1.6 ``File.generated``)."""
    from mkdocs.structure.files import File

    for uri, content in generated_pages().items():
        files.append(File.generated(config, uri, content=content))
    return files


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """Links to repository files that the site shows as pages lead to those pages."""
    return rehome_links(markdown, DOCS_DIR / page.file.src_uri, page.file.src_uri)
