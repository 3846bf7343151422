// The public HTTP API, as the console uses it. Every call carries the operator's key (if
// any), and every non-2xx answer becomes an ApiError holding the problem document.

const KEY_STORAGE = "scanclean.apiKey";

export function apiKey() {
  return sessionStorage.getItem(KEY_STORAGE) || "";
}

export function setApiKey(key) {
  if (key) sessionStorage.setItem(KEY_STORAGE, key);
  else sessionStorage.removeItem(KEY_STORAGE);
}

function authHeaders() {
  const key = apiKey();
  return key ? { Authorization: `Bearer ${key}` } : {};
}

/** A failed call: `status`, the RFC 9457 `problem` (or a stand-in) and `retryAfter` (s). */
export class ApiError extends Error {
  constructor(status, problem, retryAfter) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
    this.retryAfter = retryAfter;
  }
}

function toError(status, bodyText, retryAfterHeader) {
  let problem;
  try {
    problem = JSON.parse(bodyText);
  } catch {
    problem = { title: `HTTP ${status}`, detail: bodyText.slice(0, 300) };
  }
  if (status === 0) problem = { title: "No answer", detail: "the server could not be reached" };
  const wait = Number.parseInt(retryAfterHeader || "", 10);
  return new ApiError(status, problem, Number.isFinite(wait) ? wait : null);
}

/** GET a path; JSON by default, an ArrayBuffer with `{ binary: true }`. */
export async function get(path, { binary = false } = {}) {
  let response;
  try {
    response = await fetch(path, { headers: authHeaders(), cache: "no-store" });
  } catch {
    throw toError(0, "", null);
  }
  if (!response.ok) {
    throw toError(response.status, await response.text(), response.headers.get("Retry-After"));
  }
  return binary ? response.arrayBuffer() : response.json();
}

/**
 * POST /v1/jobs with the scan and its params. XMLHttpRequest, not fetch: only it reports
 * the progress of the upload itself. `onProgress(fraction)` is called as bytes leave.
 */
export function submitJob(file, params, onProgress) {
  const body = new FormData();
  body.append("scan", file, file.name);
  if (params && Object.keys(params).length) {
    body.append("params", new Blob([JSON.stringify(params)], { type: "application/json" }));
  }
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open("POST", "/v1/jobs");
    for (const [name, value] of Object.entries(authHeaders())) xhr.setRequestHeader(name, value);
    xhr.upload.onprogress = (e) => e.lengthComputable && onProgress(e.loaded / e.total);
    xhr.onload = () => {
      if (xhr.status === 202) resolve(JSON.parse(xhr.responseText));
      else reject(toError(xhr.status, xhr.responseText, xhr.getResponseHeader("Retry-After")));
    };
    xhr.onerror = () => reject(toError(0, "", null));
    xhr.send(body);
  });
}

/** Parse a `(n,) uint8` .npy file (the labels) into a Uint8Array. */
export function parseNpyUint8(buffer) {
  const bytes = new Uint8Array(buffer);
  const major = bytes[6];
  const view = new DataView(buffer);
  const headerLength = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = (major === 1 ? 10 : 12) + headerLength;
  const header = new TextDecoder().decode(bytes.subarray(major === 1 ? 10 : 12, start));
  if (!header.includes("|u1")) throw new Error(`unexpected labels dtype: ${header}`);
  return bytes.subarray(start);
}

/** Words a person can act on, for an ApiError (the problem's detail plus what to do). */
export function describe(error) {
  if (!(error instanceof ApiError)) return String(error.message || error);
  const detail = error.problem.detail || error.problem.title;
  switch (error.status) {
    case 0:
      return "The server could not be reached; check that scanclean serve is running.";
    case 401:
      return `Not authorised: ${detail}. Enter a valid API key at the top of the page.`;
    case 404:
      return `Not found: ${detail}. The job may have expired, or belong to another API key.`;
    case 413:
      return `Too large: ${detail}.`;
    case 503: {
      const wait = error.retryAfter == null ? "" : ` Try again in ${error.retryAfter} s.`;
      return `The service is busy: ${detail}.${wait}`;
    }
    default:
      return detail;
  }
}
