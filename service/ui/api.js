// Same-origin calls to the posebank API, with the credentials kept for this tab (sessionStorage: never the
// URL, never localStorage) and one readable message for every error answer.

const TOKEN_KEY = "posebank.adminToken";
const API_KEY_KEY = "posebank.apiKey";

export const credentials = {
  get adminToken() { return sessionStorage.getItem(TOKEN_KEY) || ""; },
  set adminToken(value) { setOrClear(TOKEN_KEY, value); },
  get apiKey() { return sessionStorage.getItem(API_KEY_KEY) || ""; },
  set apiKey(value) { setOrClear(API_KEY_KEY, value); },
};

function setOrClear(key, value) {
  if (value) sessionStorage.setItem(key, value); else sessionStorage.removeItem(key);
}

// What to do about an error, beside the API's own message.
const HINTS = {
  unauthorized: "enter the credential the service asks for at the top of the page",
  forbidden: "the token or key at the top of the page is wrong",
  admin_disabled: "the service has no admin token: start it with POSEBANK_ADMIN_TOKEN set",
  no_objects: "no object is ready yet: register a mesh in the Objects view",
  object_not_ready: "the object is still building",
  payload_too_large: "the file is over the service's size limit",
  job_queue_full: "the build queue is full: retry in a while",
  not_ready: "the service is still loading: retry in a moment",
  overloaded: "the service is busy: retry in a moment",
};

export class ApiError extends Error {
  constructor(status, code, message) {
    const hint = HINTS[code];
    super(`${status} ${code}: ${message}${hint ? ` (${hint})` : ""}`);
    this.status = status;
    this.code = code;
    this.apiMessage = message;
  }
}

// fetch() a same-origin API path; admin: send the admin token. Resolves to the Response of a 2xx answer,
// rejects with an ApiError for any other status (its JSON error body read) or a network failure.
export async function call(path, { method = "GET", body, admin = false, apiKey = false } = {}) {
  if (!path.startsWith("/")) throw new Error(`not a same-origin path: ${path}`);
  const headers = {};
  if (admin && credentials.adminToken) headers.Authorization = `Bearer ${credentials.adminToken}`;
  if (apiKey && credentials.apiKey) headers["X-API-Key"] = credentials.apiKey;
  let response;
  try {
    response = await fetch(path, { method, body, headers, credentials: "same-origin", cache: "no-store" });
  } catch (error) {
    throw new ApiError(0, "network_error", `the service did not answer (${error.message})`);
  }
  if (response.ok) return response;
  let code = `http_${response.status}`;
  let message = response.statusText || "error";
  try {
    const parsed = await response.json();
    if (parsed && parsed.error) ({ code, message } = parsed.error);
  } catch { /* not the API's JSON error shape: keep the status line */ }
  throw new ApiError(response.status, code, message);
}

export async function callJson(path, options) {
  const response = await call(path, options);
  return response.status === 204 ? null : response.json();
}

// An admin image (a template PNG) as an object URL; the caller revokes it.
export async function imageUrl(path) {
  const response = await call(path, { admin: true });
  return URL.createObjectURL(await response.blob());
}
