// The parameter form, generated from GET /v1/params/schema: one group per stage (and one for
// the output), one control per field with its default and description. Only fields whose
// value differs from the default are sent, so the server's scale-free defaults stay in charge.

const GROUP_TITLES = {
  large_scale: "Stage 1: large-scale noise",
  small_scale: "Stage 2: small-scale noise",
  output: "Output",
};

function resolveRef(schema, node) {
  if (!node.$ref) return node;
  return schema.$defs[node.$ref.split("/").pop()];
}

/** The field's type without its `null` alternative, and whether null is allowed. */
function fieldKind(spec) {
  if (!spec.anyOf) return { type: spec, nullable: false };
  const type = spec.anyOf.find((s) => s.type !== "null");
  return { type, nullable: spec.anyOf.some((s) => s.type === "null") };
}

function show(value) {
  if (value === null || value === undefined) return "auto";
  if (typeof value === "number" && !Number.isInteger(value)) return String(+value.toPrecision(6));
  return String(value);
}

export class ParamsForm {
  /** Build the form inside `container` from the JSON schema of DenoiseParams. */
  constructor(container, schema) {
    this.fields = new Map(); // "group.name" -> { input, kind, spec, error, resolved }
    container.replaceChildren();
    for (const [group, ref] of Object.entries(schema.properties)) {
      const groupSchema = resolveRef(schema, ref);
      // Only objects of fields become groups (``user_data`` is free JSON: API only).
      if (!groupSchema || !groupSchema.properties) continue;
      const details = document.createElement("details");
      details.className = "group";
      details.open = group === "large_scale";
      const summary = document.createElement("summary");
      summary.textContent = GROUP_TITLES[group] || group;
      summary.id = `group-${group}`;
      details.setAttribute("aria-labelledby", summary.id); // names the group ("Enabled" twice)
      const intro = document.createElement("p");
      intro.className = "help";
      intro.textContent = groupSchema.description || "";
      details.append(summary, intro);
      for (const [name, spec] of Object.entries(groupSchema.properties)) {
        const field = this.#field(`${group}.${name}`, spec);
        if (field) details.append(field);
      }
      container.append(details);
    }
  }

  #field(path, spec) {
    const id = `p-${path.replace(".", "-")}`;
    const { type, nullable } = fieldKind(spec);
    // Lists and objects (e.g. the three normal property names) have no control: the API
    // takes them, the form leaves them at their defaults.
    if (!type || type.type === "array" || type.type === "object") return null;
    const row = document.createElement("div");
    row.className = "field";
    const label = document.createElement("label");
    label.htmlFor = id;
    label.textContent = spec.title || path;
    let input;
    if (type.type === "boolean") {
      input = document.createElement("input");
      input.type = "checkbox";
    } else if (type.enum) {
      input = document.createElement("select");
      for (const option of type.enum) input.add(new Option(option, option));
    } else if (type.type === "string") {
      input = document.createElement("input");
      input.type = "text";
      if (type.pattern) input.pattern = type.pattern;
    } else {
      input = document.createElement("input");
      input.type = "number";
      input.step = type.type === "integer" ? "1" : "any";
      if (type.minimum !== undefined) input.min = type.minimum;
      if (type.maximum !== undefined) input.max = type.maximum;
      input.placeholder = nullable ? (spec.default === null ? "auto" : "off") : "";
    }
    input.id = id;
    input.name = path;
    const help = document.createElement("p");
    help.className = "help";
    help.id = `${id}-help`;
    help.textContent = `${spec.description || ""} Default: ${show(spec.default)}.`;
    const resolved = document.createElement("p");
    resolved.className = "resolved";
    resolved.id = `${id}-resolved`;
    const error = document.createElement("p");
    error.className = "field-error";
    error.id = `${id}-error`;
    error.setAttribute("role", "alert");
    input.setAttribute("aria-describedby", `${error.id} ${resolved.id} ${help.id}`);
    row.append(label, input, error, resolved, help);
    this.fields.set(path, { input, type, nullable, spec, error, resolved });
    this.#set(path, spec.default);
    return row;
  }

  #set(path, value) {
    const { input } = this.fields.get(path);
    if (input.type === "checkbox") input.checked = Boolean(value);
    else input.value = value === null || value === undefined ? "" : String(value);
  }

  #value(path) {
    const { input, nullable } = this.fields.get(path);
    if (input.type === "checkbox") return input.checked;
    if (input.tagName === "SELECT") return input.value;
    const text = input.value.trim();
    if (input.type === "text") return text === "" ? undefined : text;
    // An unparsable entry (the browser reports badInput and an empty value) is sent as "",
    // so the API names the field instead of the default being used silently.
    if (text === "") return input.validity.badInput ? "" : nullable ? null : undefined;
    return Number(text);
  }

  /** The params object to send: only what differs from the schema's defaults. */
  params() {
    const out = {};
    for (const [path, { spec }] of this.fields) {
      const value = this.#value(path);
      if (value === undefined || value === spec.default) continue;
      const [group, name] = path.split(".");
      (out[group] ??= {})[name] = value;
    }
    return out;
  }

  reset() {
    for (const [path, { spec }] of this.fields) this.#set(path, spec.default);
    this.clearErrors();
  }

  clearErrors() {
    for (const { input, error } of this.fields.values()) {
      error.textContent = "";
      input.removeAttribute("aria-invalid");
    }
  }

  /**
   * Put each `invalid-params` error next to its field; returns the errors that match no
   * field (the caller shows those in the page's message).
   */
  showErrors(errors) {
    this.clearErrors();
    const unmatched = [];
    let first = null;
    for (const { field, message } of errors) {
      const entry = this.fields.get(field);
      if (!entry) {
        unmatched.push(`${field}: ${message}`);
        continue;
      }
      entry.error.textContent = message;
      entry.input.setAttribute("aria-invalid", "true");
      entry.input.closest("details").open = true;
      first ??= entry;
    }
    if (first) {
      first.input.focus();
      first.error.scrollIntoView({ block: "nearest" });
    }
    return unmatched;
  }

  /** Show the values the last run used (job.resolved_params) beside the fields. */
  showResolved(resolved) {
    for (const [path, { resolved: slot }] of this.fields) {
      const [group, name] = path.split(".");
      const value = resolved?.[group]?.[name];
      slot.textContent = value === undefined ? "" : `Last run used: ${show(value)}`;
    }
  }
}
