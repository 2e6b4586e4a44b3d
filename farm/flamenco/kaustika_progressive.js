// SPDX-License-Identifier: GPL-3.0-or-later
//
// Flamenco job type "kaustika-progressive": every frame is split into N part tasks, each
// rendering the passes K-1, K-1+N, ... of the frame with Kaustika (seeded by their global
// pass index, so any worker renders the same pass), and one merge task per frame that
// waits for its parts and adds their film sums into the frame's image -- the image one
// machine rendering every pass gives.
//
// Install: copy this file into the `scripts/` folder next to the `flamenco-manager`
// executable (no restart needed), and install + enable the Kaustika extension in the
// Blender of every worker.  Submit from Blender's Flamenco add-on (Output Properties).
//
// The logic lives in the add-on (engine/farm.py); the Python below only checks that the
// worker's Blender has the KAUSTIKA engine (Blender silently renders with EEVEE without
// it) and hands over to it.  Keep it identical to engine/farm.py's SETUP_EXPR / MERGE_EXPR
// (tests/blender/test_farm.py checks).

const PYTHON_CHECK =
    "import bpy,sys;E=[c for c in bpy.types.RenderEngine.__subclasses__() if getattr(c,'bl_idname',0)=='KAUSTIKA'];" +
    "E or sys.exit('kaustika: the KAUSTIKA render engine is not registered on this machine: install and " +
    "enable the Kaustika extension in this Blender (without it Blender would render with EEVEE)');E=E[0]";
const SETUP_EXPR = PYTHON_CHECK + ";E.farm_setup()";
const MERGE_EXPR = PYTHON_CHECK + ";E.farm_merge()";
const PART_SUFFIX = ".kpart.npz";   // core/parts.py: the part file beside the part's image

const JOB_TYPE = {
    label: "Kaustika Progressive",
    description: "Kaustika render; each frame split into parts (pass subsets) on several workers, then merged exactly",
    settings: [
        { key: "frames", type: "string", required: true,
          eval: "f'{C.scene.frame_start}-{C.scene.frame_end}'",
          evalInfo: { showLinkButton: true, description: "Scene frame range" },
          description: "Frame range to render. Examples: '47', '1-30', '3, 5-10, 47-327'" },
        { key: "parts", type: "int32", required: true, default: 4, propargs: { min: 1, max: 1024 },
          description: "Part tasks per frame: part K renders passes K-1, K-1+N, ... of the frame" },
        { key: "passes", type: "int32", required: true, default: 64, propargs: { min: 0 },
          eval: "C.scene.kaustika.passes",
          evalInfo: { showLinkButton: true, description: "The scene's Kaustika pass count" },
          description: "Passes of the whole frame, shared out over the parts (0 = each part renders for its time)" },
        { key: "time_per_part", type: "float", required: true, default: 0.0, propargs: { min: 0.0 },
          eval: "C.scene.kaustika.time_limit",
          evalInfo: { showLinkButton: true, description: "The scene's Kaustika time limit" },
          description: "Seconds each part renders at most (0 = no limit: the passes decide)" },

        // render_output_root + add_path_components determine render_output_path.
        { key: "render_output_root", type: "string", subtype: "dir_path", required: true, visible: "submission",
          description: "Base directory of the render output; job-specific parts are appended to it" },
        { key: "add_path_components", type: "int32", required: true, default: 0, propargs: { min: 0, max: 32 },
          visible: "submission",
          description: "Number of path components of the current blend file to use in the render output path" },
        { key: "render_output_path", type: "string", subtype: "file_path", editable: false,
          eval: "str(Path(abspath(settings.render_output_root), last_n_dir_parts(settings.add_path_components), jobname, '{timestamp}', '######'))",
          description: "Final file path of the merged frames (.exr); the parts go into its parts/ folder" },

        // Automatically evaluated settings:
        { key: "blendfile", type: "string", required: true, visible: "web",
          description: "Path of the Blend file to render" },
        { key: "scene", type: "string", required: true, eval: "C.scene.name", visible: "web",
          description: "Name of the scene to render" },
    ]
};

function compileJob(job) {
    const settings = job.settings;
    const parts = checkedInt(settings.parts, "parts", 1);
    const passes = checkedInt(settings.passes, "passes", 0);
    const seconds = Number(settings.time_per_part || 0);
    if (!(seconds >= 0)) {
        throw `time_per_part must be >= 0 seconds, not ${settings.time_per_part}`;
    }
    if (passes == 0 && seconds == 0) {
        throw "passes and time_per_part are both 0: a part would never stop; set one of them";
    }
    if (passes > 0 && parts > passes) {
        throw `${parts} parts of ${passes} passes: part ${passes + 1} would render no pass; use at most ${passes} parts`;
    }
    if (!settings.blendfile) {
        throw "no blendfile setting";
    }

    const renderOutput = renderOutputPath(job);
    settings.render_output_path = renderOutput;   // the job shows the path actually used
    const renderDir = path.dirname(renderOutput);
    const pattern = path.basename(renderOutput);   // e.g. "######"
    const partsDir = path.join(renderDir, "parts");

    for (const frame of frameChunker(settings.frames, 1)) {
        const frameName = framePath(pattern, Number(frame));
        const partTasks = [];
        const partFiles = [];
        for (let k = 1; k <= parts; k++) {
            const partName = `${pattern}-part${k}of${parts}`;
            const task = author.Task(`render-${frame}-part${k}of${parts}`, "blender");
            task.addCommand(author.Command("blender-render", {
                exe: "{blender}",
                exeArgs: "{blenderArgs}",
                argsBefore: [],
                blendfile: settings.blendfile,
                args: sceneArgs(settings).concat([
                    "--engine", "KAUSTIKA",
                    "--python-exit-code", "1",
                    "--python-expr", SETUP_EXPR,
                    // A distinct file per part: Flamenco's render settings skip existing files.
                    "--render-output", path.join(partsDir, partName),
                    "--render-format", "OPEN_EXR",
                    "--render-frame", `${frame}`,
                    "--",
                    "--part", `${k}/${parts}`,
                    "--passes", `${passes}`,
                    "--time", `${seconds}`,
                ]),
            }, 1));
            partTasks.push(task);
            partFiles.push(path.join(partsDir, `${framePath(partName, Number(frame))}${PART_SUFFIX}`));
        }

        const merge = author.Task(`merge-${frame}`, "blender");
        merge.addCommand(author.Command("blender-render", {
            exe: "{blender}",
            exeArgs: "{blenderArgs}",
            argsBefore: [],
            blendfile: "",
            args: ["--python-exit-code", "1", "--python-expr", MERGE_EXPR, "--",
                   "--merge", path.join(renderDir, `${frameName}.exr`)].concat(partFiles).concat(
                   ["--stats", path.join(partsDir, `${frameName}-merge.json`)]),
        }, 1));
        for (const task of partTasks) {
            merge.addDependency(task);
            job.addTask(task);
        }
        job.addTask(merge);
    }
}

function checkedInt(value, name, minimum) {
    const number = Number(value);
    if (!Number.isInteger(number) || number < minimum) {
        throw `${name} must be an integer >= ${minimum}, not ${value}`;
    }
    return number;
}

function sceneArgs(settings) {
    return settings.scene ? ["--scene", settings.scene] : [];
}

// Blender's frame path: the first run of '#' becomes the zero-padded frame number
// (no '#': four digits appended).
function framePath(pattern, frame) {
    const match = pattern.match(/#+/);
    const width = match ? match[0].length : 4;
    // As printf("%0*d"): a minus sign takes one of the digits' places.
    let digits = `${Math.abs(frame)}`;
    while (digits.length < width - (frame < 0 ? 1 : 0)) {
        digits = "0" + digits;
    }
    if (frame < 0) {
        digits = "-" + digits;
    }
    return match ? pattern.replace(/#+/, digits) : pattern + digits;
}

function renderOutputPath(job) {
    const renderOutput = job.settings.render_output_path;
    if (!renderOutput) {
        throw "no render_output_path setting";
    }
    return renderOutput.replace(/{([^}]+)}/g, (match, name) => {
        return name == "timestamp" ? formatTimestampLocal(job.created) : match;
    });
}
