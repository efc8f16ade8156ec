// The service's REST API as the viewer uses it. The secret (API key or session token) travels
// only in `Authorization: Bearer`, never in a URL: URLs reach server logs and browser history.

/** A failed request, with the server's problem+json detail when it sent one. */
export class ApiError extends Error {
  constructor(status, title, detail) {
    super(detail || title || `HTTP ${status}`);
    this.status = status;
    this.title = title;
    this.detail = detail;
  }
}

export class Api {
  /** `base`: the server's origin (the page's own: the viewer is served by the service). */
  constructor(base = "") {
    this.base = base;
    this.secret = "";
  }

  headers(extra = {}) {
    const h = { ...extra };
    if (this.secret) h.Authorization = `Bearer ${this.secret}`;
    return h;
  }

  /** GET `path` (relative to the server); throws `ApiError` on a non-2xx answer. */
  async get(path, { accept, signal } = {}) {
    const headers = this.headers(accept ? { Accept: accept } : {});
    let r;
    try {
      r = await fetch(this.base + path, { headers, signal, cache: "no-store" });
    } catch (e) {
      if (e.name === "AbortError") throw e;
      throw new ApiError(0, "unreachable", `the server did not answer (${e.message})`);
    }
    if (!r.ok) {
      let title = r.statusText;
      let detail = "";
      try {
        const p = await r.json();
        title = p.title || title;
        detail = p.detail || "";
      } catch {
        // Not problem+json: the status says enough.
      }
      throw new ApiError(r.status, title, detail);
    }
    return r;
  }

  async json(path, opts) {
    return (await this.get(path, { ...opts, accept: "application/json" })).json();
  }

  session(id) {
    return `/v1/sessions/${encodeURIComponent(id)}`;
  }
}

/** What the page says for an `ApiError`, in the user's terms. */
export function explain(err, what) {
  if (!(err instanceof ApiError)) return `${what}: ${err.message}`;
  const server = err.detail ? ` (server: ${err.detail})` : "";
  switch (err.status) {
    case 0:
      return `${what}: ${err.detail}`;
    case 401:
      return `${what}: this server needs its API key or the session's token — enter it above${server}`;
    case 403:
      return `${what}: that key or token does not open this session${server}`;
    case 404:
      return `${what}: no such session${server}`;
    case 409:
      return `${what}: nothing to show yet${server}`;
    default:
      return `${what}: ${err.status} ${err.title}${server}`;
  }
}
