// HTTP calls to the API that served this page (same origin), with the operator's key when one is set.

const KEY = "ssg-console-key";

export class ApiError extends Error {
  constructor(status, kind, detail) {
    super(detail || kind || `HTTP ${status}`);
    this.status = status;
    this.kind = kind;
  }
}

export function apiKey() {
  return sessionStorage.getItem(KEY) || "";
}

export function setApiKey(key) {
  if (key) sessionStorage.setItem(KEY, key);
  else sessionStorage.removeItem(KEY);
}

export async function api(path, { method = "GET", body } = {}) {
  const headers = { Accept: "application/json" };
  const key = apiKey();
  if (key) headers.Authorization = `Bearer ${key}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const data = await res.json().catch(() => null);
  if (!res.ok) throw new ApiError(res.status, data && data.error, data && data.detail);
  return data;
}

// An image of the API (thumbnails) as an object URL: <img src> cannot carry the Authorization header.
export async function apiImage(path) {
  const headers = {};
  const key = apiKey();
  if (key) headers.Authorization = `Bearer ${key}`;
  const res = await fetch(path, { headers });
  if (!res.ok) return null;
  return URL.createObjectURL(await res.blob());
}

export const enc = encodeURIComponent;
