// The microphone's samples as 16-bit PCM frames of 20 ms at the context's own rate (the server
// resamples; Firefox cannot open a context at another rate than the microphone's). Frames are
// transferred to the page, not copied.
class MicFrames extends AudioWorkletProcessor {
  constructor() {
    super();
    this.size = Math.round(sampleRate / 50); // 20 ms: a whole number of 10 ms at every rate bc/1 accepts
    this.frame = new Int16Array(this.size);
    this.filled = 0;
  }

  process(inputs) {
    const channel = inputs[0] && inputs[0][0];
    if (!channel) return true;
    for (let i = 0; i < channel.length; i++) {
      const x = Math.max(-1, Math.min(1, channel[i]));
      this.frame[this.filled++] = Math.round(x * 32767);
      if (this.filled === this.size) {
        this.port.postMessage(this.frame.buffer, [this.frame.buffer]);
        this.frame = new Int16Array(this.size);
        this.filled = 0;
      }
    }
    return true;
  }
}

registerProcessor("mic-frames", MicFrames);
