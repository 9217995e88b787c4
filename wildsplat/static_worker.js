// Runs first in the report's 3D view (viser's static client opened from the disk).
//
// viser sorts its Gaussian splats in a module Web Worker made from a blob: URL. A page opened
// from the disk has an opaque origin, and Chromium fetches a module worker's script in CORS
// mode, so that worker fails to load and the splats stay in file order, the back showing
// through the front. A worker started from a data: URL is allowed, so this starts the same
// script from one, once the blob has been read, and queues the messages posted until then.
(() => {
  const blobs = new Map();
  const createObjectURL = URL.createObjectURL.bind(URL);
  URL.createObjectURL = (object) => {
    const url = createObjectURL(object);
    if (object instanceof Blob) blobs.set(url, object);
    return url;
  };
  // Forget a blob with its URL, so that the page keeps no more than viser does.
  const revokeObjectURL = URL.revokeObjectURL.bind(URL);
  URL.revokeObjectURL = (url) => {
    blobs.delete(String(url));
    revokeObjectURL(url);
  };
  const NativeWorker = window.Worker;

  class DataUrlWorker extends EventTarget {
    constructor(url, options) {
      super();
      const blob = blobs.get(String(url));
      if (blob === undefined || options?.type !== "module") return new NativeWorker(url, options);
      this.onmessage = null;
      this.onerror = null;
      this.queued = [];
      this.worker = null;
      this.terminated = false;
      const reader = new FileReader();
      reader.onload = () => {
        if (this.terminated) return;
        this.worker = new NativeWorker(reader.result, options);
        this.worker.onmessage = (event) => this.forward(new MessageEvent("message", { data: event.data }));
        this.worker.onerror = (event) => this.forward(new ErrorEvent("error", { message: event.message }));
        for (const [message, transfer] of this.queued) this.worker.postMessage(message, transfer);
        this.queued = [];
      };
      reader.readAsDataURL(new Blob([blob], { type: "text/javascript" }));
    }

    forward(event) {
      const handler = event.type === "message" ? this.onmessage : this.onerror;
      if (handler) handler.call(this, event);
      this.dispatchEvent(event);
    }

    postMessage(message, transfer) {
      if (this.worker) this.worker.postMessage(message, transfer);
      else this.queued.push([message, transfer]);
    }

    terminate() {
      this.terminated = true;
      if (this.worker) this.worker.terminate();
    }
  }

  window.Worker = DataUrlWorker;
})();
