"""benchmarks/graph_dot.py on hand-written DOT text shaped like cudaGraphDebugDotPrint's."""

from __future__ import annotations

from benchmarks.graph_dot import summarize_dot

DOT = r'''digraph dot {
subgraph cluster_1 {
label="graph_1" graph[style="dashed"];
"graph_1_node_0"[style="solid" shape="rectangle" label="0
KERNEL
ID | 0 | _Z18cat_batched_copyPf\<\<\<1,128,0\>\>\>"];
"graph_1_node_1"[style="solid" shape="record" label="{
MEMSET
| {{ID | node handle} | {1 | 0x55}}
| {{dst | value | elementSize | width} | {0x7f00 | 0 | 1 | 4194304}}
}"];
"graph_1_node_2"[style="solid" shape="rectangle" label="2
KERNEL
ID | 2 | sm90_xmma_gemm_f32f32_tf32f32_kernel"];
"graph_1_node_3"[style="solid" shape="record" label="{
MEMCPY
| {{ID | kind} | {3 | DtoD}}
| {{srcDevice | dstDevice | WidthInBytes} | {0x7f10 | 0x7f20 | 150}}
}"];
"graph_1_node_4"[style="solid" shape="rectangle" label="4
KERNEL
ID | 4 | geoscaffold_select_kernel"];
"graph_1_node_5"[style="solid" shape="rectangle" label="5
KERNEL
ID | 5 | _Z12memsetKernelPl"];
"graph_1_node_0" -> "graph_1_node_1";
"graph_1_node_1" -> "graph_1_node_2";
"graph_1_node_2" -> "graph_1_node_3";
"graph_1_node_3" -> "graph_1_node_4";
"graph_1_node_3" -> "graph_1_node_5";
}
}
'''


def test_summarize_dot_counts_kinds_and_names_the_neighbours_of_every_non_kernel():
    summary = summarize_dot(DOT)
    assert summary["nodes"] == 6 and summary["edges"] == 5
    assert summary["kinds"] == {"KERNEL": 4, "MEMSET": 1, "MEMCPY": 1}
    assert summary["forks"] == 1 and summary["joins"] == 0  # the memcpy feeds two kernels
    memset, memcpy = summary["not_kernels"]
    assert memset["kind"] == "MEMSET" and "4194304" in memset["label"]
    assert memset["before"] == ["KERNEL _Z18cat_batched_copyPf"]
    assert memset["after"] == ["KERNEL sm90_xmma_gemm_f32f32_tf32f32_kernel"]
    assert memcpy["kind"] == "MEMCPY" and "DtoD" in memcpy["label"] and "150" in memcpy["label"]
    assert memcpy["after"] == ["KERNEL geoscaffold_select_kernel", "KERNEL _Z12memsetKernelPl"]  # a kernel by its kind word


def test_summarize_dot_two_hops_and_an_empty_graph():
    two = summarize_dot(DOT, neighbours=2)
    before = two["not_kernels"][1]["before"]  # the memcpy's GEMM, then the memset before that
    assert len(before) == 2 and before[0] == "KERNEL sm90_xmma_gemm_f32f32_tf32f32_kernel"
    assert before[1] == two["not_kernels"][0]["label"] and before[1].startswith("MEMSET")
    assert summarize_dot("digraph dot {}") == {"nodes": 0, "edges": 0, "kinds": {}, "joins": 0, "forks": 0,
                                               "not_kernels": []}


# the shape of torch 2.11 / CUDA 13's dump (session 53): record labels with topoId, and every edge with attributes
DUMP = r'''digraph dot {
subgraph cluster_4 {
label="graph_4" graph[style="dashed"];
"graph_4_node_0"[style="bold" shape="record" label="{KERNEL
| {ID | 0 (topoId: 2) | triton_red_fused_native_layer_norm_0\<\<\<288,128,768\>\>\>}
| {cooperative | 0}
}"];

"graph_4_node_1"[style="solid" style="solid" shape="record" label="{MEMSET
| {{ID | node handle | dptr | pitch | value | elementSize | width | height} | {1 (topoId: 1) | 0x3 | 0x7F | 0 | 0 | 1 | 4 | 1}}}"];

"graph_4_node_2"[style="bold" shape="record" label="{KERNEL
| {ID | 2 (topoId: 0) | sm90_xmma_gemm_f32f32_tf32f32_f32_tn_n\<\<\<\{15,8\},384,231424\>\>\>}
| {cooperative | 0}
}"];

"graph_4_node_0" -> "graph_4_node_1" [headlabel=0];
"graph_4_node_1" -> "graph_4_node_2" [headlabel=0];
}
}
'''


def test_summarize_dot_reads_edges_with_attributes_and_topo_ids():
    summary = summarize_dot(DUMP)
    # an edge's "[headlabel=0]" is not a node statement of its target (it made every target "OTHER" before)
    assert summary["kinds"] == {"KERNEL": 2, "MEMSET": 1}
    assert summary["nodes"] == 3 and summary["edges"] == 2 and summary["forks"] == summary["joins"] == 0
    (memset,) = summary["not_kernels"]
    assert memset["before"] == ["KERNEL triton_red_fused_native_layer_norm_0"]
    assert memset["after"] == ["KERNEL sm90_xmma_gemm_f32f32_tf32f32_f32_tn_n"]
