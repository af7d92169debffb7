// Colours: one per object instance (stable across frames and reloads), and a heat ramp for similarities.
import { Color } from "three";

export function objectSeq(id) {
  const m = /:O(\d+)$/.exec(id);
  return m ? Number(m[1]) : hashString(id);
}

function hashString(s) {
  let h = 2166136261;
  for (let i = 0; i < s.length; i++) h = Math.imul(h ^ s.charCodeAt(i), 16777619);
  return h >>> 0;
}

// Golden-ratio hues: neighbouring sequence numbers (objects created together) get distant colours.
export function instanceColor(id, out = new Color()) {
  const seq = objectSeq(id);
  const h = (seq * 0.6180339887) % 1;
  const l = 0.5 + 0.12 * ((seq * 7) % 3) / 2;
  return out.setHSL(h, 0.7, l);
}

// Google's Turbo colour map, polynomial approximation (Mikhailov, 2019), t in [0, 1].
export function turbo(t, out = new Color()) {
  const x = Math.min(1, Math.max(0, t));
  const r = 0.13572138 + x * (4.6153926 + x * (-42.66032258 + x * (132.13108234 + x * (-152.94239396 + x * 59.28637943))));
  const g = 0.09140261 + x * (2.19418839 + x * (4.84296658 + x * (-14.18503333 + x * (4.27729857 + x * 2.82956604))));
  const b = 0.1066733 + x * (12.64194608 + x * (-60.58204836 + x * (110.36276771 + x * (-89.90310912 + x * 27.34824973))));
  return out.setRGB(Math.min(1, Math.max(0, r)), Math.min(1, Math.max(0, g)), Math.min(1, Math.max(0, b)));
}

export const PREDICATE_COLORS = {
  STANDING_ON: "#5fb3ff",
  LYING_ON: "#7fd6ff",
  SUPPORTED_BY: "#b08cff",
  ATTACHED_TO: "#ffa35f",
  INSIDE: "#ff6bd6",
  CLOSE_BY: "#9aa4b2",
  TOUCHING: "#e8e07a",
};

export const CHANGE_COLORS = { created: "#3ddc84", updated: "#ffc24b", merged: "#ff6bd6", selected: "#ffffff" };
