"""The launcher form: one field per parameter of the procedure's pydantic model.

Each field starts empty with the default as its placeholder; the line under the form
shows the focused field's meaning, limits and allowed values, or why its text is refused.
Start resolves the form through ``Procedure.resolve``, the same check as ``--set``, so
the console and the CLI accept and refuse the same values.  The operator's name is
required: the run record and the certificate name the operator.
"""

from __future__ import annotations

import typing
from typing import Any

from rich.text import Text
from textual import on
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.widgets import Input, Label, OptionList, Static
from textual.widgets.option_list import Option

from bench.errors import UserInputError
from bench.run.procedure import ParameterInfo, Procedure


def allowed_values(procedure: type[Procedure], name: str) -> tuple[str, ...]:
    """The names a list-of-choices parameter takes (``methods``), else ()."""
    def walk(tp: Any) -> tuple[str, ...]:
        if typing.get_origin(tp) is typing.Literal:
            return tuple(str(a) for a in typing.get_args(tp))
        return tuple(v for arg in typing.get_args(tp) for v in walk(arg))
    return walk(procedure.Parameters.model_fields[name].annotation)


def describe(procedure: type[Procedure], info: ParameterInfo) -> str:
    parts = [info.help or info.name]
    if info.limits:
        parts.append(info.limits)
    allowed = allowed_values(procedure, info.name)
    if allowed:
        parts.append("of " + ",".join(allowed))
    return f"{info.name}: " + "; ".join(parts) + f" (default {info.default})"


class LauncherForm(Vertical):
    """Procedure list, operator and parameter fields, and a help/error line."""

    DEFAULT_CSS = """
    LauncherForm { width: 40; height: 1fr; }
    LauncherForm #procedures { height: 5; border: none; padding: 0; }
    LauncherForm #procedures:focus { border: none; background-tint: $accent 20%; }
    LauncherForm .row { height: 1; }
    LauncherForm .row Label { width: 17; }
    LauncherForm Input, LauncherForm Input:focus { height: 1; border: none; padding: 0;
                                                   width: 1fr; }
    LauncherForm Input:focus { background: $accent 40%; }
    LauncherForm Input.-invalid, LauncherForm Input.-invalid:focus {
        background: $error 30%; border: none; height: 1; }
    LauncherForm #fields { height: 1fr; }
    LauncherForm #field-help { height: 3; color: $text-muted; }
    """

    def __init__(self, procedures: dict[str, type[Procedure]], **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.procedures = procedures
        self.current: type[Procedure] = next(iter(procedures.values()))

    def compose(self) -> ComposeResult:
        yield OptionList(*[Option(Text(name), id=name) for name in self.procedures],
                         id="procedures")
        with Horizontal(classes="row"):
            yield Label("operator")
            yield Input(placeholder="your name", id="operator")
        yield VerticalScroll(id="fields", can_focus=False)  # Tab goes field to field
        yield Static("", id="field-help", markup=False)

    def on_mount(self) -> None:
        self.query_one("#procedures", OptionList).highlighted = 0
        self._build(self.current)

    @on(OptionList.OptionHighlighted, "#procedures")
    def _picked(self, event: OptionList.OptionHighlighted) -> None:
        procedure = self.procedures.get(str(event.option.id))
        if procedure is not None and procedure is not self.current:
            self.current = procedure
            self._build(procedure)
        if procedure is not None:
            self._help(Text(f"{procedure.name}: {procedure.summary}"))

    def _build(self, procedure: type[Procedure]) -> None:
        fields = self.query_one("#fields", VerticalScroll)
        fields.remove_children()
        rows = []
        for info in procedure.parameter_info():
            field = Input(placeholder=str(info.default), id=f"param-{info.name}")
            field.tooltip = describe(procedure, info)
            rows.append(Horizontal(Label(Text(info.name)), field, classes="row"))
        fields.mount_all(rows)

    def _help(self, text: Text | str) -> None:
        self.query_one("#field-help", Static).update(text if isinstance(text, Text)
                                                     else Text(text))

    # --- reading and checking -----------------------------------------------------------
    def overrides(self) -> list[str]:
        """``key=value`` for every field the technician filled."""
        out = []
        for info in self.current.parameter_info():
            found = self.query(f"#param-{info.name}")
            if found:
                value = found.first(Input).value.strip()
                if value:
                    out.append(f"{info.name}={value}")
        return out

    def set_value(self, name: str, value: str) -> None:
        self.query_one(f"#param-{name}", Input).value = value

    def select(self, name: str) -> None:
        self.query_one("#procedures", OptionList).highlighted = list(self.procedures).index(
            name)

    def resolve(self) -> tuple[Procedure, dict[str, Any], str]:
        """The procedure, its checked parameters and the operator; UserInputError names
        the first thing wrong."""
        operator = self.query_one("#operator", Input).value.strip()
        if not operator:
            raise UserInputError("operator: type your name (the run record and the "
                                 "certificate name the operator)")
        procedure = self.current()
        return procedure, procedure.resolve(self.overrides()), operator

    @on(Input.Changed)
    def _check_field(self, event: Input.Changed) -> None:
        field_id = event.input.id or ""
        if not field_id.startswith("param-"):
            return
        name, text = field_id.removeprefix("param-"), event.value.strip()
        try:
            if text:
                self.current().resolve([f"{name}={text}"])
        except UserInputError as exc:
            event.input.add_class("-invalid")
            self._help(Text(str(exc), style="bold red"))
            return
        event.input.remove_class("-invalid")
        self._help(event.input.tooltip or "")  # type: ignore[arg-type]

    def on_descendant_focus(self, event: Any) -> None:
        widget = event.widget
        if isinstance(widget, Input) and (widget.id or "").startswith("param-"):
            self._help(str(widget.tooltip or ""))
