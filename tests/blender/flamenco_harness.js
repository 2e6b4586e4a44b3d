// Runs a Flamenco job-type script as the Manager does (goja there, node here), with the
// job-authoring API as documented (Flamenco: internal/manager/job_compilers/author.go,
// js_globals.go, js_path.go; usage/job-types): author.Task(name, type),
// author.Command(name, params, totalStepCount), task.addCommand, task.addDependency,
// job.addTask, job.settings, job.created, and the globals frameChunker, frameCount,
// formatTimestampLocal, print, alert, path, process.
//
//   node flamenco_harness.js JOB_TYPE.js SETTINGS.json
//
// prints {"job_type": JOB_TYPE, "settings": the job's settings after compileJob,
// "tasks": [{name, type, commands: [{name, parameters, totalStepCount}], dependencies:
// [task names]}]}; a compileJob that throws prints {"error": message} and exits 1.
"use strict";
const fs = require("fs");
const vm = require("vm");
const posix = require("path").posix;

const [scriptFile, settingsFile] = process.argv.slice(2);

function explodeFrames(range) {
    const frames = new Set();
    for (const part of String(range).replace(/\.\./g, "-").split(",")) {
        const ends = part.split("-").map((s) => s.trim());
        if (ends.length > 2 || ends.some((s) => !/^-?\d+$/.test(s))) {
            throw `invalid range "${range}": ${part}`;
        }
        const lo = Number(ends[0]), hi = Number(ends[ends.length - 1]);
        for (let f = lo; f <= hi; f++) frames.add(f);
    }
    if (frames.size == 0) throw `invalid range "${range}": empty range`;
    return Array.from(frames).sort((a, b) => a - b);
}

function mergeFrames(frames) {
    // Flamenco's frameRangeMerge: "3-8,13,15-17", two consecutive frames as "a,b".
    const out = [];
    let start = frames[0], prev = frames[0];
    const flush = (a, b) => {
        if (a == b) out.push(`${a}`);
        else if (a + 1 == b) out.push(`${a}`, `${b}`);
        else out.push(`${a}-${b}`);
    };
    for (const f of frames.slice(1)) {
        if (f > prev + 1) { flush(start, prev); start = f; }
        prev = f;
    }
    flush(start, prev);
    return out.join(",");
}

function frameChunker(range, chunkSize) {
    if (!(chunkSize >= 1)) throw `invalid chunk size, must be positive number: ${chunkSize}`;
    const frames = explodeFrames(range);
    const chunks = [];
    for (let i = 0; i < frames.length; i += chunkSize) chunks.push(mergeFrames(frames.slice(i, i + chunkSize)));
    return chunks;
}

class Task {
    constructor(name, type) { this.name = name; this.type = type; this.commands = []; this.dependencies = []; }
    addCommand(command) { this.commands.push(command); }
    addDependency(task) { this.dependencies.push(task); }
}

const tasks = [];
const job = {
    settings: JSON.parse(fs.readFileSync(settingsFile, "utf8")),
    created: new Date(Date.UTC(2026, 0, 2, 3, 4, 5)),
    metadata: {},
    addTask(task) { tasks.push(task); },
};
const two = (n) => `${n}`.padStart(2, "0");
const context = vm.createContext({
    author: {
        Task: (name, type) => new Task(name, type),
        Command: (name, parameters, totalStepCount) => ({ name, parameters, totalStepCount: totalStepCount || 0 }),
    },
    path: {
        basename: posix.basename, dirname: posix.dirname, join: posix.join,
        stem: (p) => posix.basename(p, posix.extname(p)),
    },
    process: { cwd: () => process.cwd(), platform: "linux" },
    frameChunker,
    frameCount: (range) => explodeFrames(range).length,
    formatTimestampLocal: (t) =>
        `${t.getFullYear()}-${two(t.getMonth() + 1)}-${two(t.getDate())}_${two(t.getHours())}${two(t.getMinutes())}${two(t.getSeconds())}`,
    print: (...args) => console.error(...args),
    alert: (...args) => console.error("ALERT", ...args),
});

const source = fs.readFileSync(scriptFile, "utf8");
let jobType;
try {
    jobType = vm.runInContext(source + "\n;compileJob(__job); JOB_TYPE;", Object.assign(context, { __job: job }),
                              { filename: scriptFile });
} catch (error) {
    console.log(JSON.stringify({ error: String(error) }));
    process.exit(1);
}
console.log(JSON.stringify({
    job_type: jobType,
    settings: job.settings,
    tasks: tasks.map((t) => ({
        name: t.name, type: t.type, commands: t.commands, dependencies: t.dependencies.map((d) => d.name),
    })),
}));
